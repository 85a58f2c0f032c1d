"""Frames: how far a half map has turned from the reference (cryoalign.refinement.frames,
cryoalign.align.map_alignment.register_rotation) and how far two half sets' poses are turned
from the truth and from each other (cryoalign.validate.poses.half_frames)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import blob_phantom
from scipy.spatial.transform import Rotation

from cryoalign.align.map_alignment import register_rotation, rotate_map
from cryoalign.geometry.rotations import geodesic_distance_deg, matrix_to_euler
from cryoalign.refinement.frames import frame_can_turn, frame_correction, frame_turns, turned_back
from cryoalign.types import CTFParams, ParticleSet
from cryoalign.validate.poses import half_frames


def _turn(rotvec_deg) -> np.ndarray:
    return Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()


def test_turned_back_poses_see_the_reference_as_the_turned_map_is_seen():
    """A map ``V' = V(C x)`` (what ``rotate_map(V', C)`` turns back onto ``V``) projected at
    ``A`` is ``V`` projected at ``turned_back(A, C)``: line integrals along z of the rotated
    volumes, computed here in real space."""
    volume = blob_phantom(32, n_blobs=10, seed=3)
    c = _turn([3.0, -5.0, 4.0])
    turned = rotate_map(volume, c.T)                  # V'(r) = V(C r)
    np.testing.assert_allclose(rotate_map(turned, c), volume, atol=0.05 * volume.max())
    rng = np.random.default_rng(4)
    for a in Rotation.random(3, random_state=rng).as_matrix():
        seen = rotate_map(turned, a).sum(axis=0)      # the image of V' at pose A
        expected = rotate_map(volume, turned_back(a, c)).sum(axis=0)
        wrong = rotate_map(volume, a @ c).sum(axis=0)  # the other order: another image
        assert np.abs(seen - expected).max() < 0.25 * np.abs(seen - wrong).max()


def test_frame_turns_are_the_rotations_a_symmetrised_map_can_take():
    centre = _turn([1.0, 2.0, 0.5])
    free = frame_turns(centre, 6.0, 2.0, "C1")
    angles = geodesic_distance_deg(free, centre)
    assert len(free) > 50 and angles.max() <= 6.0 + 1e-9 and angles[0] == 0.0
    about_z = frame_turns(np.eye(3), 6.0, 2.0, "C4")
    assert len(about_z) == 7
    np.testing.assert_allclose(about_z[:, 2], [[0.0, 0.0, 1.0]] * 7, atol=1e-12)   # z stays z
    np.testing.assert_allclose(np.sort(geodesic_distance_deg(about_z, np.eye(3))),
                               [0, 2, 2, 4, 4, 6, 6], atol=1e-9)
    assert frame_can_turn("C1") and frame_can_turn("C7")
    assert not frame_can_turn("D2") and not frame_can_turn("I")
    np.testing.assert_array_equal(frame_turns(centre, 6.0, 2.0, "O"), centre[None])


def test_a_map_turned_by_a_known_rotation_is_registered_back():
    volume = blob_phantom(48, n_blobs=14, seed=9)
    c = _turn([2.0, 4.0, -3.0])                       # 5.4 deg
    found, _ = register_rotation(rotate_map(volume, c.T), volume, 3.0, 12.0)
    assert geodesic_distance_deg(found, c) < 0.2


@pytest.mark.parametrize("symmetry, turn", [("C1", [2.0, -3.0, 4.0]), ("C4", [0.0, 0.0, 6.0])])
def test_a_halfs_turn_is_measured_from_its_particles_scores(small_spa_dataset, symmetry, turn):
    """Particles at their true poses turned by ``C`` (the poses of the map ``ref(C x)``):
    ``frame_correction`` against the true map finds ``C`` from their scores, and
    ``turned_back`` returns the true poses. For C4 the particles' map is the C4 phantom and
    only the turn about z is searched."""
    from cryoalign.align.scoring import frequency_set
    from cryoalign.fourier.slicing import prepare_transform
    from cryoalign.geometry.rotations import euler_to_matrix
    from cryoalign.io.mrc import read_map
    from cryoalign.io.relion import read_particles
    from cryoalign.refinement.calibration import likelihood_scale
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.refinement.noise_model import mean_power_whitening
    from cryoalign.runs.inputs import particle_data
    folder = small_spa_dataset(n=300, snr=0.1, seed=31, max_shift_px=1.0)
    particles = read_particles(folder / "sim" / "particles.star")
    truth, pixel = read_map(folder / "truth.mrc")
    d = particles.box_size
    data = particle_data(particles, RefineConfig(diameter_angstrom=170))
    c = _turn(turn)
    true_poses = euler_to_matrix(particles.euler_deg)
    radius = d * pixel / 20.0                      # (at 40 Å, 300 particles hold the frame to ~0.9°)
    reference = prepare_transform(truth, 2, min(0.5, (radius + 2) / d))
    whitening = mean_power_whitening(data, 128)
    beta = likelihood_scale(data, reference, frequency_set(d, radius), whitening, true_poses[:200],
                            np.arange(200), np.random.default_rng(0))
    found, sigma = frame_correction(data, np.arange(len(particles)), true_poses @ c,
                                    particles.origins_angstrom / pixel, reference, radius,
                                    whitening, symmetry, beta)
    error = geodesic_distance_deg(found, c)
    assert error < 0.5
    assert 0.01 < sigma < 0.5 and error < 4 * sigma               # the stated uncertainty holds it
    back = turned_back(true_poses @ c, found)
    assert np.median(geodesic_distance_deg(back, true_poses)) < 0.3


def _posed(rotations: np.ndarray, subsets: np.ndarray) -> ParticleSet:
    n = len(rotations)
    ctf = CTFParams(*([np.full(n, v) for v in (15000.0, 15000.0, 0.0, 300.0, 2.7, 0.1, 0.0, 0.0, 1.0)]))
    return ParticleSet(image_names=tuple(f"{i + 1:06d}@s.mrcs" for i in range(n)),
                       euler_deg=matrix_to_euler(rotations), origins_angstrom=np.zeros((n, 2)), ctf=ctf,
                       pixel_size_angstrom=1.0, box_size=32, random_subset=subsets)


def test_half_frames_measures_each_halfs_turn_and_their_difference():
    """Two halves whose poses are the truth's turned by known rotations (``E = T G^T``, as a map
    turned by ``G`` gives), with 1-deg scatter and 10% far-off poses: each half's turn from the
    truth, their angle apart, within a few times the stated precision."""
    rng = np.random.default_rng(0)
    n = 600
    truth = Rotation.random(n, random_state=rng).as_matrix()
    subsets = np.where(np.arange(n) % 2 == 0, 1, 2)
    g = {1: _turn([0.0, 0.0, 2.0]), 2: _turn([1.0, -2.0, 0.5])}
    est = np.empty_like(truth)
    for h in (1, 2):
        idx = subsets == h
        scatter = Rotation.from_rotvec(np.radians(rng.normal(0, 1.0, (idx.sum(), 3)))).as_matrix()
        est[idx] = truth[idx] @ scatter @ g[h].T
    far = rng.choice(n, n // 10, replace=False)
    est[far] = Rotation.random(len(far), random_state=rng).as_matrix()
    frames = half_frames(_posed(est, subsets), _posed(truth, subsets))
    assert 0 < frames.precision_deg < 0.2
    for h in (1, 2):
        expected = geodesic_distance_deg(g[h], np.eye(3))
        assert abs(frames.to_truth_deg[h - 1] - expected) < 4 * frames.precision_deg
        assert geodesic_distance_deg(frames.rotations[h - 1], g[h]) < 4 * frames.precision_deg
    between = geodesic_distance_deg(g[1], g[2])
    assert abs(frames.between_deg - between) < 4 * frames.precision_deg
    # the same poses of the mirrored map (J A J, J = diag(1, 1, -1)) measure the same frames
    # once the flip is known, and nonsense without it
    j = np.diag([1.0, 1.0, -1.0])
    mirrored = _posed(j @ est @ j, subsets)
    unflipped = half_frames(mirrored, _posed(truth, subsets), flipped=True)
    assert abs(unflipped.between_deg - frames.between_deg) < 1e-6
    assert half_frames(mirrored, _posed(truth, subsets)).precision_deg > 10 * frames.precision_deg
