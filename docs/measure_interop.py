"""Measure the interop figures quoted in docs/conventions.md ("Evidence").

Run from the repository root, with RELION 3.1's binaries on PATH:

    PYTHONPATH=.:tests .venv/bin/python docs/measure_interop.py

It uses the helpers of the tests (tests/relion_tools.py, tests/test_relion_interop.py,
tests/test_slicing.py, tests/conftest.py) and prints one line per figure. Work files go to
a temporary folder that is removed afterwards.
"""

from __future__ import annotations

import contextlib
import datetime
import io
import shutil
import sys
import tempfile
from pathlib import Path

import mrcfile
import numpy as np
from scipy.ndimage import gaussian_filter

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "tests"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from conftest import blob_phantom  # noqa: E402
from relion_tools import run_relion  # noqa: E402
from test_relion_interop import ncc  # noqa: E402
from test_slicing import real_space_rotate, relion_matrix  # noqa: E402

from cryoalign.cli.main import main as cli  # noqa: E402
from cryoalign.density.phantom import load_phantom  # noqa: E402
from cryoalign.fourier.slicing import project  # noqa: E402
from cryoalign.io.mrc import write_map  # noqa: E402
from cryoalign.io.relion import read_particles, write_particles  # noqa: E402
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set  # noqa: E402


def spa_vs_relion_project(work: Path, volume, pixel, n: int = 50) -> dict:
    """``cryoalign simulate spa --poses`` vs ``relion_project --ang --ctf``, image by image."""
    write_map(work / "map.mrc", volume, pixel)
    config = SPAConfig(n_particles=n, max_shift_px=4.0, astigmatism_angstrom=2000.0)
    given = random_particle_set(config, volume.shape[0], pixel, np.random.default_rng(5),
                                stack_name="unused.mrcs")
    write_particles(work / "poses.star", given.replace(root=str(work)))
    assert quiet_cli(["simulate", "spa", "--map", str(work / "map.mrc"), "--poses",
                str(work / "poses.star"), "--out", str(work / "ours")]) == 0
    run_relion(["relion_project", "--i", "map.mrc", "--o", "relion", "--ang", "poses.star",
                "--ctf"], work)
    ours = mrcfile.read(work / "ours" / "particles.mrcs")
    theirs = mrcfile.read(work / "relion.mrcs")
    scores = np.array([ncc(a, b) for a, b in zip(ours, theirs)])
    ratio = ours.std(axis=(1, 2)) / theirs.std(axis=(1, 2))
    return {"n": n, "min": scores.min(), "median": np.median(scores),
            "std_ratio_min": ratio.min(), "std_ratio_max": ratio.max(),
            "max_shift_px": config.max_shift_px, "astig": config.astigmatism_angstrom}


def subtomo_vs_relion(work: Path, volume, pixel, n: int = 4) -> dict:
    """Subtomograms (no wedge, 3D origins) vs ``relion_project --3d_rot``, and their sum
    along z vs ``relion_project --ang`` (2D origins)."""
    small = volume[16:48, 16:48, 16:48]
    write_map(work / "map32.mrc", small, pixel)
    assert quiet_cli(["simulate", "subtomo", "--map", str(work / "map32.mrc"), "--out",
                str(work / "tomo"), "--n", str(n), "--tilt-range=-90,90",
                "--max-shift-px", "2", "--seed", "4"]) == 0
    run_relion(["relion_project", "--i", "map32.mrc", "--o", "rot", "--3d_rot", "--ang",
                "tomo/particles.star"], work)
    particles = read_particles(work / "tomo" / "particles.star")
    rot3d = [ncc(mrcfile.read(work / "tomo" / particles.image_names[i]),
                 mrcfile.read(work / f"rot{i + 1:06d}.mrc")) for i in range(n)]
    flat = particles.replace(dimensionality=2,
                             origins_angstrom=particles.origins_angstrom[:, :2],
                             image_names=tuple(f"{i + 1:06d}@x.mrcs" for i in range(n)))
    write_particles(work / "poses2d.star", flat.replace(root=str(work)))
    run_relion(["relion_project", "--i", "map32.mrc", "--o", "proj", "--ang",
                "poses2d.star"], work)
    theirs = mrcfile.read(work / "proj.mrcs")
    summed = [ncc(mrcfile.read(work / "tomo" / particles.image_names[i]).sum(axis=0),
                  theirs[i]) for i in range(n)]
    return {"n": n, "rot3d_min": min(rot3d), "sum_min": min(summed)}


def reconstruct(work: Path, volume, pixel, n: int = 800) -> float:
    """``relion_reconstruct --ctf`` on our STAR + stack vs the map, inside r < 0.4 D."""
    write_map(work / "map.mrc", volume, pixel)
    assert quiet_cli(["simulate", "spa", "--map", str(work / "map.mrc"), "--out",
                str(work / "sim"), "--n", str(n), "--seed", "3"]) == 0
    run_relion(["relion_reconstruct", "--i", "particles.star", "--o", "rec.mrc", "--ctf"],
               work / "sim")
    rec = mrcfile.read(work / "sim" / "rec.mrc")
    d = volume.shape[0]
    g = np.arange(d) - d // 2
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    inside = x ** 2 + y ** 2 + z ** 2 < (0.4 * d) ** 2
    return ncc(rec[inside], volume[inside])


def projector_vs_real_space(n: int = 10) -> dict:
    """Fourier-slice projection vs the real-space line integral (scipy map_coordinates,
    cubic spline, summed along z) of the 48 px blob phantom at ``n`` random poses."""
    volume = blob_phantom(48)
    rng = np.random.default_rng(0)
    raw, smooth = [], []
    for _ in range(n):
        a = relion_matrix(rng.uniform([-180, 0, -180], [180, 180, 180]))
        ours = project(volume, a[None])[0]
        ref = real_space_rotate(volume, a).sum(axis=0)
        raw.append(ncc(ours, ref))
        smooth.append(ncc(gaussian_filter(ours, 1.0), gaussian_filter(ref, 1.0)))
    return {"n": n, "raw_min": min(raw), "smooth_min": min(smooth)}


def quiet_cli(argv: list[str]) -> int:
    """Run the ``cryoalign`` CLI with its one-line report suppressed."""
    with contextlib.redirect_stdout(io.StringIO()):
        return cli(argv)


def main() -> int:
    if not (shutil.which("relion_project") and shutil.which("relion_reconstruct")):
        print("relion_project / relion_reconstruct not on PATH", file=sys.stderr)
        return 1
    version = run_relion(["relion_project", "--version"], Path.cwd()).strip().splitlines()
    version = version[0].replace("RELION version:", "").strip() if version else "?"
    volume, pixel = load_phantom()
    print(f"date: {datetime.date.today().isoformat()}")
    print(f"RELION: {version}")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "spa").mkdir()
        s = spa_vs_relion_project(work / "spa", volume, pixel)
        print(f"spa --poses vs relion_project --ang --ctf: {s['n']} particles "
              f"(shifts up to ±{s['max_shift_px']:g} px, astigmatism up to {s['astig']:g} Å): "
              f"min NCC {s['min']:.5f}, median {s['median']:.5f}; "
              f"std ratio {s['std_ratio_min']:.4f}..{s['std_ratio_max']:.4f}")
        (work / "tomo").mkdir()
        t = subtomo_vs_relion(work / "tomo", volume, pixel)
        print(f"subtomo vs relion_project --3d_rot (3D origins): {t['n']} subtomograms: "
              f"min NCC {t['rot3d_min']:.5f}")
        print(f"subtomo summed along z vs relion_project --ang: min NCC {t['sum_min']:.5f}")
        (work / "rec").mkdir()
        r = reconstruct(work / "rec", volume, pixel)
        print(f"relion_reconstruct --ctf of our STAR + stack (800 particles, no noise) vs map, "
              f"r < 0.4 D: NCC {r:.4f}")
    p = projector_vs_real_space()
    print(f"projector vs real-space line integral: {p['n']} random poses: min NCC "
          f"{p['raw_min']:.5f} (raw), {p['smooth_min']:.5f} (both Gaussian-filtered, "
          f"sigma 1 px, as tests/test_slicing.py)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
