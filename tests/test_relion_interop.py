"""The real RELION 3.1 agrees with cryoalign's simulator and reads its files.

These tests fix the Euler, origin-sign and CTF conventions: ``relion_project --ang --ctf``
and ``cryoalign simulate spa --poses`` must make the same images from the same STAR file.
"""

from __future__ import annotations

from pathlib import Path

import mrcfile
import numpy as np
import pytest
from relion_tools import run_relion

from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import read_particles, write_particles
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set

pytestmark = pytest.mark.relion


def ncc(a, b):
    return float(np.corrcoef(np.ravel(a), np.ravel(b))[0, 1])


@pytest.fixture
def map_file(tmp_path, cftr_map) -> Path:
    volume, pixel = cftr_map
    path = tmp_path / "map.mrc"
    write_map(path, volume, pixel)
    return path


def test_simulate_poses_matches_relion_project_image_by_image(tmp_path, map_file, cftr_map):
    volume, pixel = cftr_map
    config = SPAConfig(n_particles=24, max_shift_px=4.0, astigmatism_angstrom=2000.0)
    given = random_particle_set(config, volume.shape[0], pixel, np.random.default_rng(5),
                                stack_name="unused.mrcs")
    write_particles(tmp_path / "poses.star", given.replace(root=str(tmp_path)))
    assert cli(["simulate", "spa", "--map", str(map_file), "--poses",
                str(tmp_path / "poses.star"), "--out", str(tmp_path / "ours")]) == 0
    run_relion(["relion_project", "--i", "map.mrc", "--o", "relion", "--ang", "poses.star",
                "--ctf"], tmp_path)
    ours = mrcfile.read(tmp_path / "ours" / "particles.mrcs")
    theirs = mrcfile.read(tmp_path / "relion.mrcs")
    scores = [ncc(a, b) for a, b in zip(ours, theirs)]
    assert min(scores) >= 0.99, scores
    # same amplitude scale, not only the same shape
    np.testing.assert_allclose(ours.std(axis=(1, 2)), theirs.std(axis=(1, 2)), rtol=0.01)
    # and our STAR carries the same poses RELION was given
    back = read_particles(tmp_path / "ours" / "particles.star")
    np.testing.assert_allclose(back.euler_deg, given.euler_deg, atol=1e-6)
    np.testing.assert_allclose(back.origins_angstrom, given.origins_angstrom, atol=1e-6)


def test_relion_reconstruct_reads_our_star_and_stack(tmp_path, map_file, cftr_map):
    volume, _ = cftr_map
    assert cli(["simulate", "spa", "--map", str(map_file), "--out", str(tmp_path / "sim"),
                "--n", "800", "--seed", "3"]) == 0
    run_relion(["relion_reconstruct", "--i", "particles.star", "--o", "rec.mrc", "--ctf"],
               tmp_path / "sim")
    rec = mrcfile.read(tmp_path / "sim" / "rec.mrc")
    d = volume.shape[0]
    g = np.arange(d) - d // 2
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    inside = x ** 2 + y ** 2 + z ** 2 < (0.4 * d) ** 2
    assert ncc(rec[inside], volume[inside]) >= 0.95


def test_subtomogram_without_wedge_sums_to_relion_projection(tmp_path, cftr_map):
    volume, pixel = cftr_map
    small = volume[16:48, 16:48, 16:48]          # a 32 px map (the molecule's core)
    write_map(tmp_path / "map32.mrc", small, pixel)
    assert cli(["simulate", "subtomo", "--map", str(tmp_path / "map32.mrc"),
                "--out", str(tmp_path / "tomo"), "--n", "3", "--tilt-range=-90,90",
                "--max-shift-px", "2"]) == 0
    particles = read_particles(tmp_path / "tomo" / "particles.star")
    flat = particles.replace(dimensionality=2,
                             origins_angstrom=particles.origins_angstrom[:, :2],
                             image_names=tuple(f"{i + 1:06d}@x.mrcs" for i in range(3)))
    write_particles(tmp_path / "poses2d.star", flat.replace(root=str(tmp_path)))
    run_relion(["relion_project", "--i", "map32.mrc", "--o", "proj", "--ang", "poses2d.star"],
               tmp_path)
    theirs = mrcfile.read(tmp_path / "proj.mrcs")
    for i in range(3):
        sub = mrcfile.read(tmp_path / "tomo" / particles.image_names[i])
        assert ncc(sub.sum(axis=0), theirs[i]) >= 0.99


def test_subtomogram_matches_relion_3d_rotation_with_3d_origin(tmp_path, cftr_map):
    volume, pixel = cftr_map
    small = volume[16:48, 16:48, 16:48]
    write_map(tmp_path / "map32.mrc", small, pixel)
    assert cli(["simulate", "subtomo", "--map", str(tmp_path / "map32.mrc"),
                "--out", str(tmp_path / "tomo"), "--n", "2", "--tilt-range=-90,90",
                "--max-shift-px", "2", "--seed", "4"]) == 0
    run_relion(["relion_project", "--i", "map32.mrc", "--o", "rot", "--3d_rot", "--ang",
                "tomo/particles.star"], tmp_path)
    particles = read_particles(tmp_path / "tomo" / "particles.star")
    for i in range(2):
        ours = mrcfile.read(tmp_path / "tomo" / particles.image_names[i])
        theirs = mrcfile.read(tmp_path / f"rot{i + 1:06d}.mrc")
        assert ncc(ours, theirs) >= 0.99
