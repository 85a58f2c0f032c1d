"""Frames: how far a half map has turned from the reference (cryoalign.refinement.frames,
cryoalign.align.map_alignment.register_rotation) and how far two half sets' poses are turned
from the truth and from each other (cryoalign.validate.poses.half_frames)."""

from __future__ import annotations

import numpy as np
from conftest import blob_phantom, symmetric_blob_phantom
from scipy.spatial.transform import Rotation

from cryoalign.align.map_alignment import rotate_map
from cryoalign.geometry.rotations import geodesic_distance_deg, matrix_to_euler
from cryoalign.refinement.frames import commuting_part, frame_correction, turned_back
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


def test_commuting_part_keeps_what_the_point_group_allows():
    tilt, about_z = _turn([1.5, -1.0, 0.0]), _turn([0.0, 0.0, 7.0])
    mixed = about_z @ tilt
    np.testing.assert_array_equal(commuting_part(mixed, "C1"), mixed)
    c4 = commuting_part(mixed, "C4")
    np.testing.assert_allclose(c4[2], [0.0, 0.0, 1.0], atol=1e-12)   # a rotation about z
    assert geodesic_distance_deg(c4, about_z) < 0.1
    np.testing.assert_array_equal(commuting_part(mixed, "D2"), np.eye(3))


def test_a_turned_half_map_is_found_and_turned_back(tmp_path):
    volume = blob_phantom(48, n_blobs=14, seed=9)
    pixel = 3.0
    c = _turn([2.0, 4.0, -3.0])                       # 5.4 deg
    found = frame_correction(rotate_map(volume, c.T), volume, pixel, 12.0)
    assert geodesic_distance_deg(found, c) < 0.2
    c4_map = symmetric_blob_phantom(48, "C4", seed=2)
    about_z = _turn([0.0, 0.0, 6.0])
    found = frame_correction(rotate_map(c4_map, about_z.T), c4_map, pixel, 12.0, "C4")
    assert geodesic_distance_deg(found, about_z) < 0.3
    np.testing.assert_allclose(found[2], [0.0, 0.0, 1.0], atol=1e-12)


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
        assert abs(frames.to_truth_deg[h - 1] - geodesic_distance_deg(g[h], np.eye(3))) < 4 * frames.precision_deg
        assert geodesic_distance_deg(frames.rotations[h - 1], g[h]) < 4 * frames.precision_deg
    between = geodesic_distance_deg(g[1], g[2])
    assert abs(frames.between_deg - between) < 4 * frames.precision_deg
