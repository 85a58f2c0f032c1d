"""Tests of cryoalign.geometry.so3_grids (HEALPix/Hopf grids, covering radius, local)."""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.geometry.so3_grids import (
    covering_radius_deg,
    healpix_grid,
    hopf_children,
    hopf_grid,
    hopf_rotations,
    local_grid,
    orientation_grid,
)


def scipy_distance_deg(A, B) -> np.ndarray:
    return np.rad2deg((Rotation.from_matrix(np.reshape(A, (-1, 3, 3)))
                       * Rotation.from_matrix(np.reshape(B, (-1, 3, 3))).inv()).magnitude())


# ---------------------------------------------------------------------- HEALPix

@pytest.mark.parametrize("order,count", [(0, 72), (1, 576), (2, 4608), (3, 36864)])
def test_healpix_grid_counts_and_step(order, count):
    euler, step = healpix_grid(order)
    assert euler.shape == (count, 3)
    assert step == 60.0 / 2 ** order
    n_psi = 6 * 2 ** order
    psi = euler[:n_psi, 2]
    np.testing.assert_allclose(psi, np.arange(n_psi) * 360.0 / n_psi, atol=1e-12)
    assert np.all(euler[:, 2] >= 0) and np.all(euler[:, 2] < 360)
    assert np.all(euler[:, 1] >= 0) and np.all(euler[:, 1] <= 180)
    # all orientations are distinct
    A = euler_to_matrix(euler)
    q = Rotation.from_matrix(A).as_quat(canonical=True)
    assert len(np.unique(np.round(q, 9), axis=0)) == count


@pytest.mark.parametrize("order", [0, 1, 2])
def test_healpix_grid_directions_are_nested_healpix(order):
    euler, _ = healpix_grid(order)
    nside, n_psi = 2 ** order, 6 * 2 ** order
    A = euler_to_matrix(euler).reshape(-1, n_psi, 3, 3)
    # the viewing direction in the map frame is A^T e_z = third row of A
    vec = np.stack(hp.pix2vec(nside, np.arange(12 * nside ** 2), nest=True), axis=-1)
    np.testing.assert_allclose(A[:, :, 2, :], np.broadcast_to(vec[:, None], A[:, :, 2].shape),
                               atol=1e-12)
    # RELION order: direction-major, psi-minor
    assert np.ptp(euler.reshape(-1, n_psi, 3)[:, :, :2], axis=1).max() == 0


# ------------------------------------------------------------------------- Hopf

def hopf_quat_reference(theta, phi, psi):
    """Yershova et al. (2010) Hopf coordinates -> scalar-first quaternion."""
    return np.array([np.cos(theta / 2) * np.cos(psi / 2), np.cos(theta / 2) * np.sin(psi / 2),
                     np.sin(theta / 2) * np.cos(phi + psi / 2),
                     np.sin(theta / 2) * np.sin(phi + psi / 2)])


@pytest.mark.parametrize("order", [0, 1, 2])
def test_hopf_grid_matches_cryodrgn_construction(order):
    q = hopf_grid(order)
    nside, n_psi = 2 ** order, 6 * 2 ** order
    assert q.shape == (72 * 8 ** order, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    assert np.all(q[:, 0] >= 0)
    rng = np.random.default_rng(order)
    for i in rng.integers(0, len(q), 40):
        theta, phi = hp.pix2ang(nside, i // n_psi, nest=True)
        psi = (i % n_psi + 0.5) * 2 * np.pi / n_psi
        ref = hopf_quat_reference(theta, phi, psi)
        assert min(np.abs(q[i] - ref).max(), np.abs(q[i] + ref).max()) < 1e-14
    A = hopf_rotations(order)
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(A, ref, atol=1e-14)
    idx = rng.integers(0, len(q), 17)
    np.testing.assert_allclose(hopf_rotations(order, idx), ref[idx], atol=1e-14)
    # distinct rotations
    assert len(np.unique(np.round(q, 9), axis=0)) == len(q)


@pytest.mark.parametrize("order", [0, 1, 2])
def test_hopf_children_partition_and_nesting(order):
    n_parent = 72 * 8 ** order
    parents = np.arange(n_parent)
    children = hopf_children(order, parents)
    assert children.shape == (n_parent, 8)
    np.testing.assert_array_equal(np.sort(children.ravel()), np.arange(8 * n_parent))
    # each child lies inside its parent's (S^2 pixel x psi interval) Hopf cell
    nside, n_psi = 2 ** order, 6 * 2 ** order
    c = children.ravel()
    child_pix, child_psi = np.divmod(c, 2 * n_psi)
    theta, phi = hp.pix2ang(2 * nside, child_pix, nest=True)
    parent_of_child = np.repeat(parents, 8)
    np.testing.assert_array_equal(hp.ang2pix(nside, theta, phi, nest=True),
                                  parent_of_child // n_psi)
    child_psi_rad = (child_psi + 0.5) * 2 * np.pi / (2 * n_psi)
    lo = (parent_of_child % n_psi) * 2 * np.pi / n_psi
    assert np.all((child_psi_rad > lo) & (child_psi_rad < lo + 2 * np.pi / n_psi))
    # and, where the Hopf section is regular (northern hemisphere), close to the parent
    step = 60.0 / 2 ** order
    p_theta, _ = hp.pix2ang(nside, parents // n_psi, nest=True)
    north = p_theta < np.pi / 2
    d = scipy_distance_deg(np.repeat(hopf_rotations(order, parents[north]), 8, axis=0),
                           hopf_rotations(order + 1, children[north].ravel()))
    assert d.max() < step


def test_hopf_children_of_subset():
    idx = np.array([5, 0, 71])
    ch = hopf_children(0, idx)
    np.testing.assert_array_equal(ch, hopf_children(0, np.arange(72))[idx])
    with pytest.raises(ValueError):
        hopf_children(0, [72])


# -------------------------------------------------------------- covering radius

def test_covering_radius_of_identity_is_haar_angle():
    rng = np.random.default_rng(30)
    mx, mean, p99 = covering_radius_deg(np.eye(3)[None], 40000, rng)
    # Haar rotation angle: E[t] = pi/2 + 2/pi; density (1 - cos t)/pi
    assert abs(mean - np.rad2deg(np.pi / 2 + 2 / np.pi)) < 1.0
    assert mean < p99 <= mx <= 180.0
    assert mx > 175


def test_covering_radius_of_klein_group():
    # {1, i, j, k}: max_q min distance = 2 arccos(1/2) = 120 degrees
    grid = Rotation.from_quat(np.eye(4)).as_matrix()
    mx, mean, _ = covering_radius_deg(grid, 40000, np.random.default_rng(31))
    assert 110 < mx <= 120 + 1e-6
    # brute force with scipy on the same kind of probes
    probes = Rotation.random(4000, random_state=32).as_matrix()
    ref = scipy_distance_deg(np.repeat(probes, 4, axis=0), np.tile(grid, (4000, 1, 1)))
    assert abs(ref.reshape(-1, 4).min(axis=1).mean() - mean) < 1.5


def _radii(kind):
    rng = np.random.default_rng(33)
    out = []
    for order in range(3):
        if kind == "healpix":
            euler, step = healpix_grid(order)
            grid = euler_to_matrix(euler)
        else:
            grid, step = hopf_rotations(order), 60.0 / 2 ** order
        out.append((step, covering_radius_deg(grid, 20000, rng)))
    return out


@pytest.mark.parametrize("kind", ["healpix", "hopf"])
def test_covering_radius_below_step_and_halving(kind):
    radii = _radii(kind)
    for order, (step, (mx, mean, p99)) in enumerate(radii):
        print(f"{kind} order {order}: step {step:.3f} deg, covering radius max {mx:.3f}, "
              f"mean {mean:.3f}, p99 {p99:.3f} deg")
        assert mean < p99 <= mx < step
    for (_, r0), (_, r1) in zip(radii[:-1], radii[1:]):
        assert 0.35 < r1[0] / r0[0] < 0.65
        assert 0.4 < r1[1] / r0[1] < 0.6


# ------------------------------------------------------------------ local grid

@pytest.mark.parametrize("half_width,step", [(5.0, 1.0), (3.0, 0.5), (2.0, 0.25)])
def test_local_grid_ball(half_width, step):
    C = Rotation.random(random_state=34).as_matrix()
    K = local_grid(C, half_width, step)
    d = scipy_distance_deg(K, np.broadcast_to(C, K.shape))
    assert np.all(d <= half_width + 1e-9)
    np.testing.assert_allclose(K[0], C, atol=1e-15)
    expected = 4 / 3 * np.pi * (half_width / step) ** 3
    assert abs(len(K) - expected) < 0.06 * expected
    # offsets C^T K are rotation vectors on the cubic lattice step * Z^3
    v = np.rad2deg(Rotation.from_matrix(C.T @ K).as_rotvec()) / step
    np.testing.assert_allclose(v, np.round(v), atol=1e-8)
    assert len(np.unique(np.round(v), axis=0)) == len(K)
    np.testing.assert_allclose(np.linalg.det(K), 1.0, atol=1e-12)


def test_local_grid_small_width_is_center_only():
    C = Rotation.random(random_state=35).as_matrix()
    K = local_grid(C, 0.5, 1.0)
    assert K.shape == (1, 3, 3)
    np.testing.assert_allclose(K[0], C, atol=1e-15)
    with pytest.raises(ValueError):
        local_grid(C, 1.0, 0.0)


# ---------------------------------------------------------- orientation_grid

@pytest.mark.parametrize("step,order", [(100.0, 0), (60.0, 0), (59.9, 1), (30.0, 1),
                                        (16.0, 2), (15.0, 2), (14.9, 3)])
def test_orientation_grid_picks_coarsest_sufficient_order(step, order):
    if order == 3:
        # avoid building the 36864-rotation grid twice: check the count only
        assert len(orientation_grid(step)) == 72 * 8 ** 3
        return
    A = orientation_grid(step)
    np.testing.assert_allclose(A, euler_to_matrix(healpix_grid(order)[0]), atol=0)
    assert 60.0 / 2 ** order <= step
    np.testing.assert_allclose(np.linalg.det(A), 1.0, atol=1e-12)
    with pytest.raises(ValueError):
        orientation_grid(0.0)
