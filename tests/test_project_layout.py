"""A RELION project as users have it: image names relative to the project folder.

RELION runs every job from the project folder and names images relative to it
(``Refine3D/job010/run_data.star`` holding ``000001@Extract/job005/Movies/a.mrcs``). The
round trip here: a RELION 3.0 STAR of that layout (no ``rlnImageSize``, origins in pixels,
the pixel size as detector pixel and magnification) -> ``cryoalign refine`` run from the
project folder -> ``relion_reconstruct`` on its ``particles.star``, run from the project
folder as RELION jobs run -> a map that agrees with ``cryoalign reconstruct`` of the same
file, started from another folder.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import mrcfile
import numpy as np
import pytest
from relion_tools import run_relion

from cryoalign.fourier.filters import fourier_crop
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import read_particles
from cryoalign.io.star import read_star
from cryoalign.validate.fsc import fsc

BOX, PIXEL, N = 32, 6.0, 300
STACK = "Extract/job005/Movies/a.mrcs"


def cryoalign(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """The real command line, run in ``cwd`` (as a user in a shell)."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    result = subprocess.run([sys.executable, "-m", "cryoalign.cli.main", *args], cwd=cwd,
                            capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def relion30_star(particles, names: list[str]) -> str:
    """A RELION 3.0 particle table (one block, optics per row, origins in pixels, pixel size
    as rlnDetectorPixelSize / rlnMagnification, no rlnImageSize), written by hand."""
    cols = ["rlnImageName", "rlnMicrographName", "rlnDefocusU", "rlnDefocusV",
            "rlnDefocusAngle", "rlnVoltage", "rlnSphericalAberration", "rlnAmplitudeContrast",
            "rlnAngleRot", "rlnAngleTilt", "rlnAnglePsi", "rlnOriginX", "rlnOriginY",
            "rlnDetectorPixelSize", "rlnMagnification"]
    lines = ["", "data_", "", "loop_"] + [f"_{c} #{k + 1}" for k, c in enumerate(cols)]
    c, e, o = particles.ctf, particles.euler_deg, particles.origins_angstrom / PIXEL
    for i, name in enumerate(names):
        lines.append(f"{name} Movies/mic{i % 7}.mrc {c.defocus_u_angstrom[i]:.2f} "
                     f"{c.defocus_v_angstrom[i]:.2f} {c.defocus_angle_deg[i]:.3f} 300 2.7 0.1 "
                     f"{e[i, 0]:.4f} {e[i, 1]:.4f} {e[i, 2]:.4f} {o[i, 0]:.4f} {o[i, 1]:.4f} "
                     f"{PIXEL:.1f} 10000")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def project(small_spa_dataset, cftr_map):
    """``proj/``: Extract/job005/Movies/a.mrcs, Refine3D/job010/run_data.star (RELION 3.0,
    names relative to proj/), start.mrc; simulated by cryoalign in another folder."""
    root = small_spa_dataset(n=N, snr=0.5, seed=5, max_shift_px=3.0, box=BOX,
                             private="layout")      # its own: the stack is moved out of sim/
    volume = fourier_crop(cftr_map[0], BOX)
    proj = root / "proj"
    (proj / "Extract/job005/Movies").mkdir(parents=True)
    (proj / "Refine3D/job010").mkdir(parents=True)
    shutil.move(root / "sim" / "particles.mrcs", proj / STACK)
    truth = read_particles(root / "sim" / "particles.star")
    names = [f"{i + 1:06d}@{STACK}" for i in range(N)]
    (proj / "Refine3D/job010/run_data.star").write_text(relion30_star(truth, names))
    write_map(proj / "start.mrc", volume, PIXEL)
    return root, proj, names, volume


def star_image_names(path: Path) -> list[str]:
    blocks = read_star(path)
    return list(blocks["particles"]["rlnImageName"])


@pytest.mark.relion
def test_refine_output_in_a_relion_project_is_read_by_relion_and_cryoalign(project):
    root, proj, names, volume = project
    cryoalign("refine", "--particles", "Refine3D/job010/run_data.star", "--reference",
              "start.mrc", "--out", "Cryoalign/job011", "--max-iter", "1",
              "--global-iterations", "0", "--diameter", "150", cwd=proj)
    run = proj / "Cryoalign/job011"
    # (a) names relative to the project folder, at the top level and in each iteration
    assert star_image_names(run / "particles.star") == names
    assert star_image_names(run / "iterations/it_001/particles.star") == names
    # (b) RELION, run from the project folder as its jobs are
    run_relion(["relion_reconstruct", "--i", "Cryoalign/job011/particles.star", "--o",
                "Cryoalign/relion.mrc", "--ctf"], proj)
    # (c) every cryoalign command, from another folder
    elsewhere = root / "elsewhere"
    elsewhere.mkdir()
    cryoalign("reconstruct", "--particles", str(run / "particles.star"), "--out", "ours.mrc",
              cwd=elsewhere)
    cryoalign("info", str(run / "particles.star"), cwd=elsewhere)
    theirs = mrcfile.read(proj / "Cryoalign/relion.mrc")
    ours = mrcfile.read(elsewhere / "ours.mrc")
    agree = fsc(theirs, ours, PIXEL).values
    shells = int(0.9 * BOX / 2)                   # to 0.9 Nyquist, as the C1 interop test
    print(f"FSC(relion_reconstruct, cryoalign reconstruct) to 0.9 Nyquist: min "
          f"{agree[1:shells + 1].min():.4f}; ours vs truth 0.5 at "
          f"{fsc(ours, volume, PIXEL).resolution_angstrom(0.5):.2f} Å")
    assert agree[1:shells + 1].min() >= 0.9, agree
    # against the truth: 12.37 Å measured (Nyquist 12 Å: shell 15.5 of 16); 13.5 Å leaves 1.3
    # shells of margin. Every refined psi turned by 6 degrees reads 15.6 Å and fails it (RELION
    # and ours still agree to 0.92 on those poses; the old bound, 24 Å, passed them)
    assert fsc(ours, volume, PIXEL).resolution_angstrom(0.5) < 13.5


def test_relion30_project_star_without_image_size_is_read_from_anywhere(project, monkeypatch):
    root, proj, names, _ = project
    for where in (proj, root, proj / "Refine3D"):
        monkeypatch.chdir(where)
        p = read_particles(proj / "Refine3D/job010/run_data.star")
        assert p.box_size == BOX and p.pixel_size_angstrom == pytest.approx(PIXEL)
        assert p.image_names == tuple(names)
        from cryoalign.io.relion import resolve_image_path
        assert resolve_image_path(p, 0) == (str(proj / STACK), 0)
        assert p.root == str(proj)        # fixed at reading: dask workers elsewhere agree


def test_simulate_takes_a_poses_star_without_image_names(project, tmp_path):
    """What ``relion_project --ang`` takes: angles, origins and CTFs, no rlnImageName (RELION
    3.1 format; cryoalign also takes the 3.0 one, which relion_project 3.1.3 refuses)."""
    from cryoalign.io.relion import write_particles
    from cryoalign.io.star import write_star
    root, proj, _, _ = project
    given = read_particles(proj / "Refine3D/job010/run_data.star")
    write_particles(tmp_path / "named.star", given)
    blocks = read_star(tmp_path / "named.star")
    blocks["particles"] = blocks["particles"].drop(columns=["rlnImageName"])
    write_star(tmp_path / "poses31.star", blocks)
    text = (proj / "Refine3D/job010/run_data.star").read_text().split("\n")
    del text[next(i for i, line in enumerate(text) if line.startswith("_rlnImageName "))]
    text = [line.split(" ", 1)[1] if "@" in line else line for line in text]
    (tmp_path / "poses30.star").write_text("\n".join(text))
    for star in ("poses31.star", "poses30.star"):
        out = tmp_path / f"sim_{star[:-5]}"
        cryoalign("simulate", "spa", "--map", str(root / "truth.mrc"), "--out", out.name,
                  "--poses", star, "--snr", "1", cwd=tmp_path)
        made = read_particles(out / "particles.star")
        np.testing.assert_allclose(made.euler_deg, given.euler_deg, atol=1e-6)
        np.testing.assert_allclose(made.origins_angstrom, given.origins_angstrom, atol=1e-6)
        np.testing.assert_allclose(made.ctf.defocus_u_angstrom, given.ctf.defocus_u_angstrom)
        assert mrcfile.mmap(out / "particles.mrcs").data.shape == (N, BOX, BOX)
    if shutil.which("relion_project"):                # RELION takes the same 3.1 file
        run_relion(["relion_project", "--i", str(root / "truth.mrc"), "--o", "rp", "--ang",
                    "poses31.star", "--ctf"], tmp_path)
        assert mrcfile.mmap(tmp_path / "rp.mrcs").data.shape == (N, BOX, BOX)
