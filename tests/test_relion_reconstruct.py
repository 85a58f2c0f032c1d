"""Reconstruction interop with RELION 3.1: each tool reconstructs the other's particles;
and the detection of RELION's binaries that decides whether such tests run, skip or fail
(``tests/conftest.py``)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import mrcfile
import numpy as np
import pytest
from conftest import RELION_BINARIES, REQUIRE_RELION_ENV, dpkg_says_installed, relion_decision
from relion_tools import run_relion

from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import write_particles
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set
from cryoalign.validate.fsc import fsc

N_PARTICLES = 1500


def two_thirds_nyquist_min(curve) -> float:
    d = 2 * (len(curve.values) - 1)
    return float(curve.values[1: int(round(2 / 3 * d / 2)) + 1].min())


@pytest.fixture
def relion_particles(tmp_path, cftr_map):
    """``relion_project --ang --ctf`` output with shifts and astigmatic CTFs, no noise."""
    volume, pixel = cftr_map
    write_map(tmp_path / "map.mrc", volume, pixel)
    poses = random_particle_set(SPAConfig(n_particles=N_PARTICLES, max_shift_px=3.0),
                                volume.shape[0], pixel, np.random.default_rng(11),
                                stack_name="unused.mrcs")
    write_particles(tmp_path / "poses.star", poses.replace(root=str(tmp_path)))
    run_relion(["relion_project", "--i", "map.mrc", "--o", "proj", "--ang", "poses.star",
                "--ctf"], tmp_path)
    return tmp_path / "proj.star"


@pytest.mark.relion
def test_cryoalign_reconstructs_relion_project_output(tmp_path, relion_particles, cftr_map):
    volume, pixel = cftr_map
    assert cli(["reconstruct", "--particles", str(relion_particles), "--out",
                str(tmp_path / "ours.mrc"), "--threads", "2"]) == 0
    ours = mrcfile.read(tmp_path / "ours.mrc")
    assert two_thirds_nyquist_min(fsc(ours, volume, pixel)) >= 0.9
    for name in ("ours_half1.mrc", "ours_half2.mrc", "ours_fsc.csv", "ours_fsc.png", "ours.json"):
        assert (tmp_path / name).stat().st_size > 0


@pytest.mark.relion
def test_relion_reconstructs_cryoalign_particles(tmp_path, cftr_map):
    volume, pixel = cftr_map
    write_map(tmp_path / "map.mrc", volume, pixel)
    assert cli(["simulate", "spa", "--map", str(tmp_path / "map.mrc"), "--out",
                str(tmp_path / "sim"), "--n", str(N_PARTICLES), "--seed", "12"]) == 0
    run_relion(["relion_reconstruct", "--i", "particles.star", "--o", "relion.mrc", "--ctf"],
               tmp_path / "sim")
    assert cli(["reconstruct", "--particles", str(tmp_path / "sim" / "particles.star"),
                "--out", str(tmp_path / "ours.mrc")]) == 0
    theirs = mrcfile.read(tmp_path / "sim" / "relion.mrc")
    ours = mrcfile.read(tmp_path / "ours.mrc")
    assert two_thirds_nyquist_min(fsc(theirs, volume, pixel)) >= 0.9
    assert two_thirds_nyquist_min(fsc(theirs, ours, pixel)) >= 0.9


@pytest.mark.relion
def test_noisy_true_pose_resolution_within_10_percent_of_relion(tmp_path, cftr_map):
    """5,000 particles, 64 px, SNR 0.05, CTF: FSC-vs-truth 0.5 of both reconstructions.
    About 12 s on 2 cores (relion_reconstruct about half of it, most of that fixed cost):
    cheap enough for the default run. With 1,500-2,000 particles it saves ~3 s, but the two
    resolutions come within 1% of each other (measured 8.5 vs 8.5 Å, 8.1 vs 8.1 Å), so
    the comparison would say less; at 5,000 ours was 6.17 Å and RELION's 6.35 Å."""
    volume, pixel = cftr_map
    write_map(tmp_path / "map.mrc", volume, pixel)
    assert cli(["simulate", "spa", "--map", str(tmp_path / "map.mrc"), "--out", str(tmp_path / "sim"),
                "--n", "5000", "--snr", "0.05", "--seed", "2"]) == 0
    run_relion(["relion_reconstruct", "--i", "particles.star", "--o", "relion.mrc", "--ctf"],
               tmp_path / "sim")
    assert cli(["reconstruct", "--particles", str(tmp_path / "sim" / "particles.star"),
                "--out", str(tmp_path / "ours.mrc"), "--threads", "2"]) == 0
    theirs = fsc(mrcfile.read(tmp_path / "sim" / "relion.mrc"), volume, pixel).resolution_angstrom(0.5)
    ours = fsc(mrcfile.read(tmp_path / "ours.mrc"), volume, pixel).resolution_angstrom(0.5)
    assert ours <= 1.1 * theirs, (ours, theirs)


# ------------------------------------------------------------ RELION detection (conftest)


def fake_which(missing: tuple[str, ...]):
    return lambda name: None if name in missing else f"/usr/bin/{name}"


@pytest.mark.parametrize("missing, required, package, decision, named", [
    ((), False, False, "run", ()),
    ((), True, True, "run", ()),
    (("relion_reconstruct",), False, False, "skip", ("relion_reconstruct",)),
    (("relion_star_printtable",), False, False, "skip", ("relion_star_printtable",)),
    (RELION_BINARIES, False, False, "skip", ("relion_project", "relion_reconstruct")),
    (("relion_reconstruct",), True, False, "fail", ("relion_reconstruct", REQUIRE_RELION_ENV)),
    (("relion_star_printtable",), True, False, "fail", ("relion_star_printtable",)),
    (RELION_BINARIES, False, True, "fail", (*RELION_BINARIES, "dpkg -s relion")),
])
def test_relion_missing_is_a_skip_only_where_relion_is_not_expected(missing, required, package,
                                                                     decision, named):
    got, reason = relion_decision(fake_which(missing), required, package)
    assert got == decision, reason
    for word in named:
        assert word in reason, reason
    if decision == "fail":
        assert set(missing) <= set(reason.replace(",", " ").split()), reason


def test_dpkg_status_is_read_from_its_status_line():
    head = "Package: relion\nPriority: optional\n"
    assert dpkg_says_installed(head + "Status: install ok installed\nVersion: 3.1.3-3+b1\n")
    assert not dpkg_says_installed(head + "Status: deinstall ok config-files\n")
    assert not dpkg_says_installed(head + "Status: install ok not-installed\n")
    assert not dpkg_says_installed("")


def test_conftest_fails_relion_tests_where_relion_is_expected_but_missing(tmp_path):
    """The real conftest in a pytest session of its own, with a PATH that holds no RELION:
    skipped by default; an error at setup, naming the binaries, when CI says RELION is
    installed or when dpkg says so (a fake dpkg on that PATH)."""
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    relion: needs RELION\n")
    (tmp_path / "test_x.py").write_text("import pytest\n\n\n@pytest.mark.relion\n"
                                        "def test_needs_relion():\n    pass\n\n\n"
                                        "def test_plain():\n    pass\n")
    empty, with_dpkg = tmp_path / "empty", tmp_path / "dpkg"
    empty.mkdir()
    with_dpkg.mkdir()
    (with_dpkg / "dpkg").write_text("#!/bin/sh\necho 'Package: relion'\n"
                                   "echo 'Status: install ok installed'\n")
    (with_dpkg / "dpkg").chmod(0o755)

    def session(path: Path, **env: str) -> tuple[int, str]:
        clean = {k: v for k, v in os.environ.items() if k != REQUIRE_RELION_ENV}
        clean.update(PATH=str(path), PYTEST_DISABLE_PLUGIN_AUTOLOAD="1", **env)
        p = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-rA",
                            "test_x.py"], cwd=tmp_path, capture_output=True, text=True,
                           timeout=120, env=clean)
        return p.returncode, p.stdout + p.stderr

    rc, out = session(empty)
    assert rc == 0 and "1 passed, 1 skipped" in out, out
    for rc, out in (session(empty, **{REQUIRE_RELION_ENV: "1"}), session(with_dpkg)):
        assert rc == 1 and "1 passed, 1 error" in out, out          # an error at its setup
        assert "ERROR test_x.py::test_needs_relion" in out
        assert "relion_project, relion_reconstruct" in out, out
    rc, out = session(empty, **{REQUIRE_RELION_ENV: "0"})
    assert rc == 0 and "1 passed, 1 skipped" in out, out
