"""Reconstruction interop with RELION 3.1: each tool reconstructs the other's particles."""

from __future__ import annotations

import mrcfile
import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import write_particles
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set
from cryoalign.validate.fsc import fsc
from relion_tools import run_relion

pytestmark = pytest.mark.relion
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


def test_cryoalign_reconstructs_relion_project_output(tmp_path, relion_particles, cftr_map):
    volume, pixel = cftr_map
    assert cli(["reconstruct", "--particles", str(relion_particles), "--out",
                str(tmp_path / "ours.mrc"), "--threads", "2"]) == 0
    ours = mrcfile.read(tmp_path / "ours.mrc")
    assert two_thirds_nyquist_min(fsc(ours, volume, pixel)) >= 0.9
    for name in ("ours_half1.mrc", "ours_half2.mrc", "ours_fsc.csv", "ours_fsc.png", "ours.json"):
        assert (tmp_path / name).stat().st_size > 0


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


@pytest.mark.slow
def test_noisy_true_pose_resolution_within_10_percent_of_relion(tmp_path, cftr_map):
    """5,000 particles, 64 px, SNR 0.05, CTF: FSC-vs-truth 0.5 of both reconstructions."""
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
