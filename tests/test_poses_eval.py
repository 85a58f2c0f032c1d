"""Pose evaluation: errors vanish after a global rotation and a hand flip; shifts in Å."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from cryoalign.geometry.rotations import matrix_to_euler
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set
from cryoalign.validate.poses import evaluate_poses


def test_global_rotation_and_flip_are_factored_out(rng):
    truth = random_particle_set(SPAConfig(n_particles=200), 32, 2.0, rng)
    true = Rotation.from_euler("ZYZ", truth.euler_deg, degrees=True).as_matrix().transpose(0, 2, 1)
    g = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    rotated = truth.replace(euler_deg=matrix_to_euler(true @ g.T))
    res = evaluate_poses(rotated, truth)
    assert res.angular_error_deg.max() < 1e-6 and not res.flipped
    j = np.diag([1.0, 1.0, -1.0])
    mirrored = truth.replace(euler_deg=matrix_to_euler(j @ true @ j))
    assert evaluate_poses(mirrored, truth).summary()["median_angular_error_deg"] > 10
    flip = evaluate_poses(mirrored, truth, allow_flip=True)
    assert flip.flipped and flip.angular_error_deg.max() < 1e-6


def test_errors_of_perturbed_poses_and_origins(rng):
    truth = random_particle_set(SPAConfig(n_particles=300), 32, 2.0, rng)
    true = Rotation.from_euler("ZYZ", truth.euler_deg, degrees=True)
    noise = Rotation.from_rotvec(rng.standard_normal((300, 3)) * np.radians(2.0))
    est = truth.replace(euler_deg=(noise * true).as_euler("ZYZ", degrees=True),
                        origins_angstrom=truth.origins_angstrom + [3.0, 4.0])
    s = evaluate_poses(est, truth).summary()
    # |rotvec| of an isotropic Gaussian with sigma 2° per axis: Maxwell median 1.538 sigma
    assert abs(s["median_angular_error_deg"] - 1.538 * 2.0) < 0.35
    # the same image shift in every view is no offset of the map: almost none is taken out
    assert s["map_offset_angstrom"] < 0.6
    assert abs(s["median_shift_error_angstrom"] - 5.0) < 0.3


def test_an_offset_map_moves_every_origin_and_is_taken_out(rng):
    """A map that sits 2 Å off along (1, 2, -2)/3 shifts each particle's origin by the first
    two rows of its rotation times that offset; the evaluation fits the offset back (also
    with a mirrored hand, in the run's own frame) and the origins' errors vanish, while
    truly wrong origins stay wrong."""
    truth = random_particle_set(SPAConfig(n_particles=300), 32, 2.0, rng)
    rotations = Rotation.from_euler("ZYZ", truth.euler_deg, degrees=True).as_matrix().transpose(0, 2, 1)
    t = 2.0 * np.array([1.0, 2.0, -2.0]) / 3.0
    seen = np.einsum("nij,j->ni", rotations[:, :2], t)
    moved = truth.replace(origins_angstrom=truth.origins_angstrom + seen)
    ev = evaluate_poses(moved, truth)
    np.testing.assert_allclose(ev.map_offset_angstrom, t, atol=1e-9)
    assert ev.shift_error_angstrom.max() < 1e-9
    j = np.diag([1.0, 1.0, -1.0])
    mirrored = j @ rotations @ j
    seen_mirrored = np.einsum("nij,j->ni", mirrored[:, :2], t)
    flipped = truth.replace(euler_deg=matrix_to_euler(mirrored),
                            origins_angstrom=truth.origins_angstrom + seen_mirrored)
    ev = evaluate_poses(flipped, truth, allow_flip=True)
    assert ev.flipped and ev.shift_error_angstrom.max() < 1e-9
    wrong = moved.replace(origins_angstrom=moved.origins_angstrom + rng.normal(0, 1.0, (300, 2)))
    assert np.median(evaluate_poses(wrong, truth).shift_error_angstrom) > 0.8
