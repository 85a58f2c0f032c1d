"""Per-particle pose sigmas: the Laplace fit of a posterior on the final lattice, the
isotropic sigma of an anisotropic covariance, and the calibration figures."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from cryoalign.align.modes import FAR_BIN_DEG
from cryoalign.align.oversampling import oversampled_lattice
from cryoalign.align.pose_uncertainty import (
    isotropic_sigma,
    laplace_covariance,
    lattice_coordinates,
    pose_sigmas,
)
from cryoalign.validate.calibration import error_calibration


def _gaussian_posterior(covariance: np.ndarray, step_deg: float, radius_deg: float, b: int = 3,
                        mode: np.ndarray | None = None):
    """The final lattice around random poses, and the log-posterior of a Gaussian of
    ``covariance`` ``(5, 5)`` in (rotation vector rad, origin px) centred on each pose (or
    at ``mode`` ``(5,)`` from it), computed here from scipy's rotation vectors."""
    rng = np.random.default_rng(4)
    lattice = oversampled_lattice(np.eye(3), step_deg, radius_deg, 0.5, 1.5)
    centres = Rotation.random(b, random_state=5).as_matrix()
    rotations = np.einsum("bij,kjl->bkil", centres, lattice.rotations)
    centre_origins = rng.uniform(-2, 2, (b, 2))
    origins = centre_origins[:, None] + lattice.origins[None]
    v = np.stack([Rotation.from_matrix(c.T @ r).as_rotvec() for c, rs in zip(centres, rotations)
                  for r in rs]).reshape(b, -1, 3)
    o = origins - centre_origins[:, None]
    x = np.concatenate([np.broadcast_to(v[:, None], (b, len(o[0]), len(v[0]), 3)),
                        np.broadcast_to(o[:, :, None], (b, len(o[0]), len(v[0]), 2))], axis=3)
    x = x - (np.zeros(5) if mode is None else mode)
    rank = -0.5 * np.einsum("bski,ij,bskj->bsk", x, np.linalg.inv(covariance), x)
    return rotations, centres, origins, centre_origins, rank + 7.0


@pytest.mark.parametrize("sigma_deg", [0.3, 1.5, 6.0])
def test_laplace_fit_recovers_a_gaussian_posterior_narrower_or_wider_than_the_lattice(sigma_deg):
    """On the default final lattice (0.94° steps, 3.76° radius) the fit returns the
    covariance of an exact Gaussian log-posterior, anisotropic and with rotation-origin
    correlation, whether it is a third of a step wide, inside the ball, or wider than the ball."""
    s = np.radians(sigma_deg)
    sd = np.array([s, 0.6 * s, 1.3 * s, 0.25, 0.4])
    corr = np.eye(5)
    corr[0, 3] = corr[3, 0] = 0.5
    corr[1, 2] = corr[2, 1] = -0.3
    cov = corr * np.outer(sd, sd)
    rotations, centres, origins, centre_origins, rank = _gaussian_posterior(cov, 0.94, 3.76)
    v, o = lattice_coordinates(rotations, centres, origins, centre_origins)
    fit = laplace_covariance(v, o, rank, (np.radians(0.94), 0.5))
    for b in range(len(rank)):
        np.testing.assert_allclose(fit.rotation[b], cov[:3, :3], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(fit.origin[b], cov[3:, 3:], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("sigma_deg", [0.3, 1.5])
def test_polish_moves_a_narrow_posterior_to_its_mode_between_lattice_points(sigma_deg):
    """A Gaussian posterior whose mode lies between lattice points (0.4 of a step off in
    rotation, 0.3 px in origin): where it is narrower than the step, the polished pose is its
    mode (scipy's composition of the centre with the mode's rotation vector); where wider, the
    pose stays the lattice's mean."""
    from cryoalign.align.oversampling import polished_poses
    s = np.radians(sigma_deg)
    cov = np.diag([s, s, s, 0.2, 0.2]) ** 2
    mode = np.array([np.radians(0.4 * 0.94), -np.radians(0.2 * 0.94), 0.0, 0.3, -0.1])
    rotations, centres, origins, centre_origins, rank = _gaussian_posterior(cov, 0.94, 3.76, mode=mode)
    v, o = lattice_coordinates(rotations, centres, origins, centre_origins)
    fit = laplace_covariance(v, o, rank, (np.radians(0.94), 0.5))
    np.testing.assert_allclose(fit.rotation_mode, np.broadcast_to(mode[:3], (3, 3)), atol=1e-9)
    polished, shifted = polished_poses(centres, centre_origins, fit, np.radians(0.94), np.radians(3.76), 1.5)
    if sigma_deg < 0.94:
        expected = (Rotation.from_matrix(centres) * Rotation.from_rotvec(mode[:3])).as_matrix()
        np.testing.assert_allclose(polished, expected, atol=1e-9)
        np.testing.assert_allclose(shifted, centre_origins + mode[3:], atol=1e-9)
    else:
        np.testing.assert_array_equal(polished, centres)
        np.testing.assert_array_equal(shifted, centre_origins)


def test_a_flat_or_two_mode_posterior_has_no_laplace_sigma():
    """Two modes 5° apart (pseudo-symmetric mates within the ball), or a posterior flat
    along the origins: no positive-definite curvature, so no sigma (NaN)."""
    rotations, centres, origins, centre_origins, _ = _gaussian_posterior(np.eye(5), 0.94, 3.76)
    v, o = lattice_coordinates(rotations, centres, origins, centre_origins)
    mode = np.array([np.radians(2.5), 0.0, 0.0])
    width = np.radians(0.7)
    origin_term = -0.5 * np.sum(o ** 2, axis=2)[:, :, None] / 0.3 ** 2
    two_modes = np.logaddexp(-0.5 * np.sum((v - mode) ** 2, axis=2) / width ** 2,
                             -0.5 * np.sum((v + mode) ** 2, axis=2) / width ** 2)[:, None, :] + origin_term
    flat_origins = np.broadcast_to(-0.5 * np.sum(v ** 2, axis=2)[:, None, :] / width ** 2, two_modes.shape)
    for rank in (two_modes, flat_origins):
        angular, origin = pose_sigmas(laplace_covariance(v, o, rank, (np.radians(0.94), 0.5)))
        assert np.all(np.isnan(angular)) and np.all(np.isnan(origin))


def test_isotropic_sigma_matches_the_median_error_norm():
    """The per-axis sigma whose chi_3 median (1.538 sigma) is the median error norm of an
    anisotropic Gaussian, checked on 200,000 draws from scipy (the approximation is within
    0.6%); isotropic: sqrt(eigenvalue)."""
    rng = np.random.default_rng(7)
    q = Rotation.random(random_state=8).as_matrix()
    cov = q @ np.diag([4.0, 1.0, 0.25]) @ q.T
    draws = stats.multivariate_normal(np.zeros(3), cov).rvs(200_000, random_state=rng)
    expected = np.median(np.linalg.norm(draws, axis=1)) / stats.chi(3).median()
    got = isotropic_sigma(np.stack([cov, 2.25 * np.eye(3), np.full((3, 3), np.nan)]))
    assert got[0] == pytest.approx(expected, rel=0.01)
    assert got[1] == pytest.approx(1.5, rel=0.01)
    assert np.isnan(got[2])


def test_error_calibration_against_the_maxwell_law():
    """Errors drawn as sigma chi_3 are calibrated (the law's fractions in every quartile);
    errors twice as large are not."""
    rng = np.random.default_rng(9)
    sigmas = rng.uniform(0.5, 4.0, 20_000)
    errors = sigmas * stats.chi(3).rvs(20_000, random_state=rng)
    good = error_calibration(errors, sigmas, 3)
    assert good["within_1_sigma"] == pytest.approx(0.199, abs=0.01)
    assert good["within_2_sigma"] == pytest.approx(0.739, abs=0.01)
    assert good["predicted_median_error"] == pytest.approx(stats.chi(3).median() * np.median(sigmas))
    for q in good["quartiles"]:
        assert q["n"] == 5000
        assert q["within_1_sigma"] == pytest.approx(0.199, abs=4 * q["law_standard_error_1_sigma"])
        assert q["within_2_sigma"] == pytest.approx(0.739, abs=4 * q["law_standard_error_2_sigma"])
    bad = error_calibration(2 * errors, sigmas, 3)
    assert bad["within_2_sigma"] < 0.3 and bad["measured_median_error"] > 1.8 * bad["predicted_median_error"]


def test_other_mode_probability_splits_the_posterior_mass_on_the_grid(phantom_48):
    """Noise-free images of the phantom: with a sharp likelihood all the mass sits at the true
    orientation, so the other-mode probability is 0 at the true pose and 1 at a pose 90° away
    (where the far mass's median distance is 90°); with a flat one it is the share of grid
    orientations farther than 22.5° from the pose (counted here with scipy), under C1 and,
    with the C2 mate also near, under C2, and their median distance that of those points.
    With the pose's own mode sampled by the finer ball, the near side holds the ball's K / 8
    grid points' worth; the ball scores a rotation as the grid does."""
    from cryoalign.align.modes import near_ball, near_log_mass, other_mode_probability
    from cryoalign.align.scoring import (
        best_origin_scores,
        frequency_set,
        particle_terms,
        reference_block,
        shift_phases,
        shifted_particles,
    )
    from cryoalign.align.search import project_set, shift_grid
    from cryoalign.fourier.slicing import prepare_transform
    from cryoalign.fourier.transforms import rfft_centered
    from cryoalign.geometry.rotations import euler_to_matrix, matrix_to_euler
    from cryoalign.geometry.so3_grids import healpix_grid
    from cryoalign.geometry.symmetry import point_group
    from cryoalign.simulate.particles2d import SPAConfig, clean_images, random_particle_set
    true = Rotation.random(3, random_state=11).as_matrix()
    p = random_particle_set(SPAConfig(n_particles=3), 48, 2.0, np.random.default_rng(0))
    p = p.replace(euler_deg=matrix_to_euler(true), origins_angstrom=np.zeros((3, 2)))
    f = frequency_set(48, 10)
    terms = particle_terms(rfft_centered(clean_images(phantom_48, p, apply_ctf=False), 2), None,
                           np.ones(25), f)
    grid = euler_to_matrix(healpix_grid(2)[0])                 # 15°, as refine's (1.5 steps: 22.5°)
    block = reference_block(project_set(prepare_transform(phantom_48), grid, f))
    origins = shift_grid(1.0, 1.0)
    c1 = point_group("C1").operators
    turned = true @ Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix()
    sharp = 1e3 / np.max(np.sum(np.abs(terms.data) ** 2, axis=1))
    assert np.all(other_mode_probability(terms, grid, block, origins, f, true, sharp, 22.5, c1)[0] < 1e-6)
    away, distance = other_mode_probability(terms, grid, block, origins, f, turned, sharp, 22.5, c1)
    assert np.all(away > 1 - 1e-6)
    # all the mass at the grid point nearest the truth (within the grid's 7.5° reach): 90° off
    np.testing.assert_allclose(distance, 90.0, atol=7.5 + FAR_BIN_DEG)
    for group in ("C1", "C2"):
        ops = point_group(group).operators
        relative = np.einsum("mji,bsjk->bmsik", grid, np.einsum("bij,sjk->bsik", true, ops))
        angles = Rotation.from_matrix(relative.reshape(-1, 3, 3)).magnitude().reshape(3, len(grid), -1)
        nearest = np.degrees(angles.min(axis=2))
        expected = np.mean(nearest > 22.5, axis=1)
        flat, distance = other_mode_probability(terms, grid, block, origins, f, true, 1e-12, 22.5, ops)
        np.testing.assert_allclose(flat, expected, atol=1e-6)
        far_median = [np.median(a[a > 22.5]) for a in nearest]
        np.testing.assert_allclose(distance, far_median, atol=FAR_BIN_DEG)
    # the pose's own mode sampled by the finer ball: with a flat likelihood each of its K
    # points holds 1/8 of a grid point's mass
    transform = prepare_transform(phantom_48)
    ball = near_ball(2, 22.5)
    assert 60 < len(ball[0]) < 200
    near = near_log_mass(terms, transform, f, true, np.zeros((3, 2)), origins, ball, 1e-18)
    np.testing.assert_allclose(near, np.log(len(ball[0]) / 8), atol=1e-6)
    relative = np.einsum("mji,bjk->bmik", grid, true)
    angle_c1 = np.degrees(Rotation.from_matrix(relative.reshape(-1, 3, 3)).magnitude()).reshape(3, -1)
    far_count = np.sum(angle_c1 > 22.5, axis=1)
    flat, _ = other_mode_probability(terms, grid, block, origins, f, true, 1e-18, 22.5, c1,
                                     near_log_mass=near)
    np.testing.assert_allclose(flat, far_count / (far_count + len(ball[0]) / 8), atol=1e-6)
    # at one grid rotation the ball's score (per-particle projections) is the grid's
    on_grid = grid[[0, 100, 2000]]
    value, _ = best_origin_scores(terms, shifted_particles(terms, shift_phases(f, origins)),
                                  reference_block(project_set(transform, on_grid, f)))
    one = near_log_mass(terms, transform, f, on_grid, np.zeros((3, 2)), origins, (np.eye(3)[None], 1.0),
                        sharp)
    np.testing.assert_allclose(one, 0.5 * sharp * np.maximum(np.diag(np.asarray(value)), 0) ** 2, rtol=1e-4)


@pytest.mark.parametrize("q", [0.0, 0.2, 0.45, 0.7])
def test_whole_posterior_sigma_matches_the_median_of_the_mixture(q):
    """The sigma of the whole posterior against 400,000 draws of its mixture: the mode's
    Maxwell errors (sigma 3°) with probability 1 - q, else an error of 120°; its median
    error 1.538 sigma equals the draws' median."""
    from cryoalign.align.pose_uncertainty import whole_posterior_sigma
    rng = np.random.default_rng(3)
    n = 400_000
    errors = np.where(rng.random(n) < q, 120.0, 3.0 * np.linalg.norm(rng.normal(size=(n, 3)), axis=1))
    sigma = whole_posterior_sigma(np.array([3.0]), np.array([q]), np.array([120.0]))[0]
    if q < 0.5:
        assert stats.chi(3).median() * sigma == pytest.approx(np.median(errors), rel=0.01)
    else:                                    # the median is the far mode's distance itself
        assert stats.chi(3).median() * sigma == pytest.approx(120.0)
    assert sigma >= 3.0 and (q > 0 or sigma == pytest.approx(3.0))
    nan = whole_posterior_sigma(np.array([np.nan, 2.0]), np.array([0.3, 0.0]), np.array([100.0, np.nan]))
    assert np.isnan(nan[0]) and nan[1] == pytest.approx(2.0)
