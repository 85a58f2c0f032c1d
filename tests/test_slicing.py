"""Fourier-slice projector against real-space rotation and line integrals (scipy.ndimage)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.spatial.transform import Rotation

from cryoalign.fourier.slicing import project, rotate_volume


def relion_matrix(euler_deg):
    """RELION's A from scipy (independent of cryoalign.geometry)."""
    return Rotation.from_euler("ZYZ", euler_deg, degrees=True).as_matrix().T


def real_space_rotate(volume, a):
    """V_p(r) = V(A^T r) by cubic-spline interpolation, r = (x, y, z) about D//2."""
    d = volume.shape[0]
    g = np.arange(d) - d // 2
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    m = a.T @ np.stack([x, y, z]).reshape(3, -1)
    coords = np.stack([m[2], m[1], m[0]]) + d // 2
    return map_coordinates(volume, coords, order=3).reshape(volume.shape)


def ncc(a, b):
    return float(np.corrcoef(np.ravel(a), np.ravel(b))[0, 1])


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_projection_matches_real_space_line_integral(phantom_48, seed):
    rng = np.random.default_rng(seed)
    euler = rng.uniform([-180, 0, -180], [180, 180, 180])
    a = relion_matrix(euler)
    ours = project(phantom_48, a[None])[0]
    reference = real_space_rotate(phantom_48, a).sum(axis=0)      # sum along z
    assert ncc(gaussian_filter(ours, 1.0), gaussian_filter(reference, 1.0)) >= 0.99


def test_identity_projection_is_sum_along_z(phantom_48):
    ours = project(phantom_48, np.eye(3)[None])[0]
    assert ncc(ours, phantom_48.sum(axis=0)) > 0.9999


def test_point_at_plus_x_lands_at_plus_x_and_rotates_with_rot():
    d = 32
    v = np.zeros((d, d, d))
    v[d // 2, d // 2, d // 2 + 6] = 1.0           # a point at (x, y, z) = (6, 0, 0)
    v = gaussian_filter(v, 1.0)
    img = project(v, np.eye(3)[None])[0]
    y, x = np.unravel_index(np.argmax(img), img.shape)
    assert (x - d // 2, y - d // 2) == (6, 0)
    # rot = 90: A maps map x onto particle (cos 90, -sin 90)... computed independently by scipy
    a = relion_matrix([90.0, 0.0, 0.0])
    expected = a @ np.array([6.0, 0.0, 0.0])
    img = project(v, a[None])[0]
    y, x = np.unravel_index(np.argmax(img), img.shape)
    assert (x - d // 2, y - d // 2) == tuple(np.rint(expected[:2]).astype(int))


def test_centre_is_fixed_under_rotation(rng):
    d = 32
    v = np.zeros((d, d, d))
    v[d // 2, d // 2, d // 2] = 1.0
    v = gaussian_filter(v, 1.5)
    imgs = project(v, Rotation.random(5, random_state=1).as_matrix())
    for img in imgs:
        assert np.unravel_index(np.argmax(img), img.shape) == (d // 2, d // 2)


def test_rotated_volume_matches_scipy_and_projects_consistently(phantom_48):
    a = relion_matrix([30.0, 70.0, -110.0])
    ours = rotate_volume(phantom_48, a[None])
    assert ncc(ours, real_space_rotate(phantom_48, a)) >= 0.999
    assert ncc(ours.sum(axis=0), project(phantom_48, a[None])[0]) > 0.9999


def test_batched_equals_one_by_one(phantom_48):
    rots = Rotation.random(4, random_state=7).as_matrix()
    batch = project(phantom_48, rots)
    single = np.stack([project(phantom_48, r[None])[0] for r in rots])
    np.testing.assert_allclose(batch, single, rtol=1e-5, atol=1e-5 * np.abs(single).max())


def test_grouped_sampling_equals_one_pose_at_a_time(phantom_48):
    """Groups of nearby poses (a particle's local candidates) are sampled point by point
    within the group; each pose's samples must equal those of the pose alone."""
    from cryoalign.align.scoring import frequency_set
    from cryoalign.fourier.slicing import prepare_transform, sample_rotated
    transform = prepare_transform(phantom_48, 2, 0.3)
    points = frequency_set(48, 16).points
    centres = Rotation.random(3, random_state=8)
    turns = Rotation.from_rotvec(np.random.default_rng(8).normal(0, 0.03, (3 * 5, 3)))
    grouped = (centres[np.repeat(np.arange(3), 5)] * turns).as_matrix().reshape(3, 5, 3, 3)
    together = sample_rotated(transform, grouped, points)
    assert together.shape == (3, 5, len(points))
    for b in range(3):
        for k in range(5):
            alone = sample_rotated(transform, grouped[b, k][None], points)[0]
            np.testing.assert_array_equal(together[b, k], alone)


def test_gaussian_blob_projections_are_the_volume_summed_along_z():
    from cryoalign.density.blobs import GaussianBlobs
    blobs = GaussianBlobs.random(32, np.random.default_rng(0), count=5)
    # identity pose: the line integral along z is (to the sampling of a 2-px Gaussian) the sum
    summed = blobs.volume(32).sum(axis=0)
    exact = blobs.projections(np.eye(3)[None], 32)[0]
    assert np.abs(summed - exact).max() < 1e-6 * exact.max()
    # any pose: the projection of the rotated map (scipy, cubic splines) along z
    a = relion_matrix([30.0, 70.0, -40.0])
    rotated = real_space_rotate(blobs.volume(32), a).sum(axis=0)
    assert ncc(rotated, blobs.projections(a[None], 32)[0]) > 0.999


def test_compact_slices_are_the_full_grid_slices_to_bfloat16_rounding(phantom_48):
    from cryoalign.fourier.compact_slicing import compact_slices, compact_transform
    from cryoalign.fourier.slicing import central_section_points, extract_slices, prepare_transform
    rotations = Rotation.random(40, random_state=1).as_matrix()
    for pad, r_max in ((2, 0.5), (3, 0.5), (3, 0.3)):
        full = extract_slices(prepare_transform(phantom_48, pad, r_max), rotations, r_max).reshape(40, -1)
        compact = compact_slices(compact_transform(phantom_48, pad, r_max), rotations, r_max).reshape(40, -1)
        # away from the rims, where the full grid reads zero on one side (see the module)
        n = pad * 48
        grid = np.einsum("mji,pj->mpi", rotations, central_section_points(48) * n)
        interior = (np.abs(grid) < n / 2 - 1).all(axis=-1)
        error = np.abs(compact - full)[interior]
        # bfloat16 keeps 8 significant bits: each corner within 2^-9 of itself (real, imag)
        assert error.max() <= 2.0 ** -8 * np.abs(full).max()
        assert 0 < np.linalg.norm(error) < 3e-3 * np.linalg.norm(full[interior])


def test_simulated_projections_are_within_one_percent_of_exact_line_integrals():
    from cryoalign.density.blobs import GaussianBlobs
    from cryoalign.simulate.particles2d import SPAConfig, clean_images, random_particle_set
    rng = np.random.default_rng(3)
    blobs = GaussianBlobs.random(64, rng)
    particles = random_particle_set(SPAConfig(n_particles=60, max_shift_px=0.0), 64, 1.0, rng)
    rotations = np.stack([relion_matrix(e) for e in particles.euler_deg])
    exact = blobs.projections(rotations, 64)

    def errors(images):
        return (np.linalg.norm((images - exact).reshape(60, -1), axis=1)
                / np.linalg.norm(exact.reshape(60, -1), axis=1))
    simulated = errors(clean_images(blobs.volume(64), particles, apply_ctf=False))
    assert np.median(simulated) < 0.01 and simulated.max() < 0.015
    # the refinement's projector (pad 2, RELION's) is measurably less exact on the same blobs
    assert np.median(errors(project(blobs.volume(64), rotations, pad=2))) > 1.5 * np.median(simulated)
