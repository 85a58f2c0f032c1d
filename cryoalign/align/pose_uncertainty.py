"""Each particle's pose uncertainty from its posterior over a local lattice.

The final iteration's posterior-mean pass (:mod:`cryoalign.align.oversampling`) scores a
particle at lattice points ``(rotation R_k, origin o_s)`` around its pose and weights them
by ``exp(rank)``. In the coordinates ``x = (v, o)`` (``v`` the rotation vector of
``M^T R``, ``M`` the mean rotation, radians; ``o`` the origin's offset from the mean, px)
the **Laplace fit** is a quadratic fitted to ``rank`` over the scored points near the mode
(within :data:`LAPLACE_DEPTH` of the best), whose curvature ``H`` gives the covariance
``H^-1``. It reads the width from the shape of the log-posterior, so neither the lattice's
step nor its radius caps it, where the posterior's own moments over the lattice are cut
off at the ball's edge: on an exact Gaussian posterior of 1.5° per axis over the default
final lattice (0.94° steps, 3.76° radius) the fit returns 1.5° and the moments 1.33°.

:func:`pose_sigmas` reduces a covariance to one number per particle: the per-axis sigma of
the isotropic Gaussian whose error norm has the same median (:func:`isotropic_sigma`). For
an isotropic rotation error of per-axis sigma, the error angle follows ``sigma chi_3``
(Maxwell): P(angle <= sigma) = 0.199, P(<= 2 sigma) = 0.739, median 1.538 sigma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from cryoalign.align.batched_gemm import stacked_matmul
from cryoalign.geometry.rotations import matrix_to_rotvec

#: The Laplace fit uses the scored points whose log-posterior is within this of the best
#: (e^-6: 0.25% of the mode's weight), where the log-posterior of a smooth score is close
#: to quadratic.
LAPLACE_DEPTH = 6.0
#: ... at most this many of them, the best (a wide posterior has thousands within the depth),
#: besides those within one step of the best.
MAX_FIT_POINTS = 1024


@dataclass(frozen=True)
class PoseCovariance:
    """Gaussian fits of a batch of posteriors in the coordinates of the module: covariances
    of the rotation ``(B, 3, 3)`` rad^2 (of the rotation vector of ``mean^T R``) and of the
    origin ``(B, ndim, ndim)`` px^2, and the fitted modes, rotation vectors ``(B, 3)`` rad
    and origin offsets ``(B, ndim)`` px; NaN where not measurable."""

    rotation: np.ndarray
    origin: np.ndarray
    rotation_mode: np.ndarray
    origin_mode: np.ndarray


def lattice_coordinates(rotations: np.ndarray, mean_rotations: np.ndarray, origins_px: np.ndarray,
                        mean_origins_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each candidate's offset from the mean pose: rotation vectors of ``mean^T R``
    ``(B, K, 3)`` rad for rotations ``(B, K, 3, 3)`` and means ``(B, 3, 3)``, and origins
    ``(B, S, ndim)`` px minus ``(B, ndim)``."""
    turn = np.einsum("bji,bkjl->bkil", mean_rotations, rotations)
    return matrix_to_rotvec(turn), origins_px - mean_origins_px[:, None, :]


def laplace_covariance(v: np.ndarray, o: np.ndarray, rank: np.ndarray, steps: tuple[float, float],
                       depth: float = LAPLACE_DEPTH, block: int = 64) -> PoseCovariance:
    """The covariance ``H^-1`` and mode ``H^-1 g`` of the quadratic ``c + g.x - x^T H x / 2``
    in ``x = (v, o)`` fitted by least squares to ``rank`` ``(B, S, K)`` at the scored points within ``depth``
    of each particle's best (the :data:`MAX_FIT_POINTS` best of them at most), and at those
    within one lattice step of it along every axis
    (``steps``: the rotation step, radians, and the origin step, px), which a posterior
    narrower than the step needs (see the module), in rotation and origin blocks. NaN for
    a particle with fewer such points than twice the quadratic's coefficients, or whose
    fitted ``H`` is not positive definite (a posterior that is flat or has several modes).
    Particles are fitted ``block`` at a time."""
    b, ndim = len(rank), o.shape[2]
    cov = np.full((b, 3 + ndim, 3 + ndim), np.nan)
    mode = np.full((b, 3 + ndim), np.nan)
    for start in range(0, b, block):
        sl = slice(start, start + block)
        cov[sl], mode[sl] = _laplace_block(v[sl], o[sl], rank[sl], steps, depth)
    return PoseCovariance(cov[:, :3, :3], cov[:, 3:, 3:], mode[:, :3], mode[:, 3:])


def _laplace_block(v: np.ndarray, o: np.ndarray, rank: np.ndarray, steps: tuple[float, float],
                   depth: float) -> tuple[np.ndarray, np.ndarray]:
    b, s, k = rank.shape
    ndim = o.shape[2]
    dim = 3 + ndim
    values = rank.reshape(b, s * k)
    best = np.argmax(np.where(np.isfinite(values), values, -np.inf), axis=1)
    best_origin, best_rotation = np.divmod(best, k)
    rows = np.arange(b)[:, None]
    # within one step along every axis: inside the cube's circumscribed ball (1% slack)
    reach_r, reach_o = 1.01 * np.sqrt(3) * steps[0], 1.01 * np.sqrt(ndim) * steps[1]
    close_r = np.linalg.norm(v - v[rows[:, 0], best_rotation][:, None], axis=2) <= reach_r
    close_o = np.linalg.norm(o - o[rows[:, 0], best_origin][:, None], axis=2) <= reach_o
    close = (close_o[:, :, None] & close_r[:, None, :]).reshape(b, s * k)
    near = np.isfinite(values) & ((values >= np.max(values, axis=1, keepdims=True) - depth) | close)
    close &= np.isfinite(values)
    count = np.minimum(near.sum(axis=1), np.maximum(MAX_FIT_POINTS, close.sum(axis=1)))
    priority = np.where(close, np.inf, np.where(near, values, -np.inf))       # the close ones, then the best
    top = np.argsort(-priority, axis=1, kind="stable")[:, :count.max()]
    used = np.arange(top.shape[1])[None, :] < count[:, None]                 # (B, n): a near point
    origin_i, rotation_i = np.divmod(top, k)
    x = np.concatenate([v[rows, rotation_i], o[rows, origin_i]], axis=2)     # (B, n, dim)
    iu = np.triu_indices(dim)
    pair = x[..., iu[0]] * x[..., iu[1]] * np.where(iu[0] == iu[1], -0.5, -1.0)   # -x^T H x / 2
    f = np.concatenate([np.ones(x.shape[:2] + (1,)), x, pair], axis=2) * used[:, :, None]
    y = np.where(used, np.take_along_axis(values, top, 1), 0.0)
    n_coef = f.shape[2]
    # Normal equations on the near points, each feature column scaled to unit size.
    scale = np.sqrt(np.maximum(np.einsum("bnc,bnc->bc", f, f), 1e-300))
    f = f / scale[:, None, :]
    ft = np.ascontiguousarray(f.transpose(0, 2, 1))
    normal = stacked_matmul(ft, f) + 1e-10 * np.eye(n_coef)     # small GEMMs: see batched_gemm
    coef = np.linalg.solve(normal, stacked_matmul(ft, y[:, :, None]))[..., 0] / scale
    h = np.zeros((b, dim, dim))
    h[:, iu[0], iu[1]] = coef[:, 1 + dim:]
    h[:, iu[1], iu[0]] = coef[:, 1 + dim:]
    eig = np.linalg.eigvalsh(h)
    ok = (count >= 2 * n_coef) & (eig[:, 0] > 1e-9 * np.abs(eig[:, -1]))    # curved along every axis
    cov = np.full((b, dim, dim), np.nan)
    cov[ok] = np.linalg.inv(h[ok])
    mode = np.full((b, dim), np.nan)                    # the quadratic's maximum: H^-1 g
    mode[ok] = np.einsum("bij,bj->bi", cov[ok], coef[ok, 1:1 + dim])
    return cov, mode


def pose_sigmas(covariance: PoseCovariance) -> tuple[np.ndarray, np.ndarray]:
    """The per-axis sigma of each covariance (:func:`isotropic_sigma`): rotation ``(B,)``
    degrees and origin ``(B,)`` px."""
    return np.degrees(isotropic_sigma(covariance.rotation)), isotropic_sigma(covariance.origin)


def isotropic_sigma(covariance: np.ndarray) -> np.ndarray:
    """For covariances ``(B, d, d)``, the per-axis sigma ``(B,)`` of the isotropic Gaussian
    whose error norm has the same median as under that covariance (so that 1.538 sigma is
    the predicted median error angle for ``d = 3`` however anisotropic the posterior); NaN
    where the covariance is. The median of the norm comes from the Welch-Satterthwaite
    approximation ``sum_i lambda_i z_i^2 ~ c chi^2_nu`` (exact when isotropic; within 0.6%
    for eigenvalue ratios up to 100)."""
    bad = np.isnan(covariance).any(axis=(1, 2))
    eig = np.maximum(np.linalg.eigvalsh(np.where(bad[:, None, None], 1.0, covariance)), 0.0)
    total, squares = eig.sum(axis=1), np.maximum((eig ** 2).sum(axis=1), 1e-300)
    c, nu = squares / np.maximum(total, 1e-300), total ** 2 / squares
    d = covariance.shape[1]
    sigma = np.sqrt(c * stats.chi2(np.maximum(nu, 1e-6)).median() / stats.chi2(d).median())
    return np.where(bad, np.nan, np.where(total > 0, sigma, 0.0))


#: The per-axis sigma's median error angle: the median of ``chi_3`` (Maxwell).
MAXWELL_MEDIAN = float(stats.chi(3).median())


def whole_posterior_sigma(mode_sigma_deg: np.ndarray, other_mode: np.ndarray,
                          other_distance_deg: np.ndarray) -> np.ndarray:
    """The per-axis sigma ``(B,)`` (degrees) of the isotropic Gaussian whose error angle has
    the same median as the whole posterior: the local mode (error ``mode_sigma_deg chi_3``)
    with probability ``1 - other_mode``, and with probability ``other_mode`` the other modes,
    taken at their mass's median distance ``other_distance_deg``. It equals
    ``mode_sigma_deg`` where ``other_mode`` is 0, grows as the 0.5/(1 - q) quantile of the
    mode's law while the mode still holds the median, and is ``other_distance_deg / 1.538``
    once it does not (a particle more likely in another mode). NaN where ``mode_sigma_deg``
    is; a NaN distance (no mass away: ``other_mode`` 0) leaves the mode's sigma."""
    s = np.asarray(mode_sigma_deg, np.float64)
    q = np.clip(np.nan_to_num(np.asarray(other_mode, np.float64)), 0.0, 1.0)
    far = np.asarray(other_distance_deg, np.float64)
    law = stats.chi(3)
    in_mode = (1.0 - q) * law.cdf(np.where(np.isfinite(far), far, np.inf) / np.maximum(s, 1e-12)) >= 0.5
    quantile = law.ppf(np.clip(0.5 / np.maximum(1.0 - q, 1e-12), 0.0, 1.0)) / MAXWELL_MEDIAN
    return np.where(np.isnan(s), np.nan, np.where(in_mode, s * quantile, far / MAXWELL_MEDIAN))
