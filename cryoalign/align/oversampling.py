"""The posterior-mean pass with adaptive oversampling (RELION's ``adaptive_oversampling``).

A posterior mean needs the posterior's mass sampled finely wherever there is mass, and
nowhere else. The fine lattice is the local passes' own: rotation vectors ``h m`` (``m``
integer) in a ball, times origins ``h_o n`` in a disc (ball), both with their centre (the
current pose). The pass first scores the coarse sub-lattice (``m`` and ``n`` all even:
twice the spacing), keeps for each particle the coarse points holding ``fraction`` of its
posterior mass (summed over origins), and scores the fine points around them (within one
fine step along every axis: the coarse point's cell of 3 x 3 x 3) with all fine origins.
The cells overlap on their faces, so the fine point nearest any location lies in the cell
of the coarse point nearest it (in every coordinate), and a posterior narrower than the
coarse spacing is still sampled at its mode. With ``fraction = 1`` the pass scores the
whole fine lattice (the plain posterior mean over it); with a narrow posterior most of it
is skipped, and with a wide one the cost grows towards the full search instead of the
posterior being cut off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.align.pose_uncertainty import (
    PoseCovariance,
    isotropic_sigma,
    laplace_covariance,
    lattice_coordinates,
    pose_sigmas,
)
from cryoalign.align.scoring import FrequencySet, ParticleTerms
from cryoalign.align.search import (
    LOCAL_BLOCK_COEFFICIENTS,
    PoseEstimate,
    candidate_scores,
    log_posterior,
    posterior_mean_pose,
    shift_grid,
)
from cryoalign.fourier.slicing import PaddedTransform
from cryoalign.geometry.rotations import matrix_to_rotvec, rotvec_to_matrix
from cryoalign.geometry.so3_grids import cubic_ball

#: Each particle's fine rotations are topped up to a multiple of this many with the unscored
#: lattice points nearest the centre, so that a chunk is scored in a few blocks of equal size.
BLOCK_ROTATIONS = 16

#: A posterior's Laplace sigma counts as measured where the lattice's radius is at least
#: ``1 / SPREAD_REACH`` sigmas. With 1 (the fit reaching one sigma) the sigmas of CFTR at SNR
#: 0.02 came out 7% smaller (median 3.43° against 3.67°) and predicted 5.27° for 6.75°.
SPREAD_REACH = 0.5


@dataclass(frozen=True)
class OversampledLattice:
    """The fine rotation offsets ``rotations`` ``(K, 3, 3)`` (centre first), the indices of
    the coarse ones among them ``coarse`` ``(Kc,)`` and each coarse point's cell ``cells``
    ``(Kc, K)`` (the fine points within one step along every axis); the fine origin offsets
    ``origins`` ``(S, ndim)`` px (centre first) and the indices of the coarse ones
    ``coarse_origins`` ``(Sc,)``."""

    rotations: np.ndarray
    coarse: np.ndarray
    cells: np.ndarray
    origins: np.ndarray
    coarse_origins: np.ndarray


def oversampled_lattice(turn: np.ndarray, step_deg: float, half_width_deg: float,
                        shift_step_px: float, shift_radius_px: float, ndim: int = 2) -> OversampledLattice:
    """The lattices of one posterior-mean pass: rotation offsets ``turn @ R(h m)`` for
    integer ``m`` with ``|h m| <= half_width_deg`` (``h = step_deg``; the local passes'
    :func:`~cryoalign.geometry.so3_grids.local_grid`, turned the same way) and origin
    offsets :func:`~cryoalign.align.search.shift_grid` ``(shift_radius_px, shift_step_px)``;
    the coarse points are those of all-even ``m`` (and origins of all-even multiples of the
    step)."""
    m = cubic_ball(half_width_deg / step_deg)
    coarse = np.flatnonzero(np.all(m % 2 == 0, axis=1))
    cells = np.all(np.abs(m[coarse][:, None, :] - m[None]) <= 1, axis=2)
    origins = shift_grid(shift_radius_px, shift_step_px, ndim)
    on_grid = np.rint(origins / shift_step_px).astype(int)
    return OversampledLattice(turn @ rotvec_to_matrix(np.radians(step_deg) * m), coarse, cells,
                              origins, np.flatnonzero(np.all(on_grid % 2 == 0, axis=1)))


def significant_cells(mass: np.ndarray, fraction: float) -> np.ndarray:
    """For posterior masses ``(B, K)`` (each row summing to 1), the mask ``(B, K)`` of the
    fewest cells, largest first, whose masses add up to at least ``fraction``."""
    order = np.argsort(-mass, axis=1, kind="stable")
    ranked = np.take_along_axis(mass, order, 1)
    before = np.cumsum(ranked, axis=1) - ranked                  # mass of the larger cells
    keep = np.zeros(mass.shape, dtype=bool)
    np.put_along_axis(keep, order, before < fraction, 1)
    return keep


@dataclass(frozen=True)
class OversampledPose:
    """The posterior-mean poses (:class:`~cryoalign.align.search.PoseEstimate`, whose
    ``scores`` are each particle's best fine candidate's), what was scored (one
    ``(particles, origins, rotations)`` triple per block of equal sizes) and each
    particle's angular (degrees) and origin (px) sigmas ``(B, 2)`` from the Laplace fit of
    its posterior (:func:`~cryoalign.align.pose_uncertainty.laplace_covariance`; where
    that is not measurable, the posterior being flat or multimodal within the lattice: the
    lattice's radii, degrees and px); ``measured`` ``(B,)`` says where the fit held and the
    lattice reaches past twice the angular sigma (:data:`SPREAD_REACH`; elsewhere the
    posterior is wider than the lattice can tell)."""

    estimate: PoseEstimate
    blocks: tuple[tuple[int, int, int], ...]
    sigmas: np.ndarray
    measured: np.ndarray


def oversampled_posterior_mean(terms: ParticleTerms, transform: PaddedTransform, freqs: FrequencySet,
                               centers: np.ndarray, center_origins_px: np.ndarray,
                               lattice: OversampledLattice, fraction: float = 0.999,
                               coverage: PaddedTransform | None = None,
                               prior: tuple[np.ndarray, float] | None = None,
                               likelihood_scale: float = 1.0,
                               max_coefficients: int = LOCAL_BLOCK_COEFFICIENTS,
                               kernel: str = "numpy",
                               origin_prior: tuple[np.ndarray, float] | None = None,
                               polish: bool = False) -> OversampledPose:
    """Posterior-mean poses around ``centers`` ``(B, 3, 3)`` and ``center_origins_px``
    ``(B, ndim)`` on ``lattice`` (see the module): weights ``exp`` of the log-posterior
    (:func:`~cryoalign.align.search.log_posterior`) over the fine rotations scored for each
    particle (the cells of its significant coarse points, topped up to a multiple of
    :data:`BLOCK_ROTATIONS` with the lattice points nearest the centre) x all fine origins,
    in blocks of particles with equal numbers of fine rotations. ``prior`` and
    ``origin_prior`` as in :func:`~cryoalign.align.search.local_search`."""
    b, k, n_origins = len(centers), len(lattice.rotations), len(lattice.origins)
    rotations = np.einsum("bij,kjl->bkil", centers, lattice.rotations)  # (B, K, 3, 3)
    coarse = rotations[:, lattice.coarse]
    coarse_origins = lattice.origins[lattice.coarse_origins]
    scores = candidate_scores(terms, transform, freqs, coarse, center_origins_px, coarse_origins,
                              coverage, max_coefficients, kernel)
    rank = log_posterior(scores, coarse, prior, likelihood_scale,
                         center_origins_px[:, None] + coarse_origins[None], origin_prior)   # (B, Sc, Kc)
    w = np.exp(rank - rank.reshape(b, -1).max(axis=1)[:, None, None]).sum(axis=1)
    kept = significant_cells(w / w.sum(axis=1, keepdims=True), fraction)
    todo = (kept.astype(np.int64) @ lattice.cells.astype(np.int64)) > 0  # (B, K)
    fine_rank = np.full((b, n_origins, k), -np.inf)                     # -inf: not scored
    best = np.empty(b)
    blocks = [(b, len(coarse_origins), len(lattice.coarse))]
    sizes = np.minimum(k, -(-todo.sum(axis=1) // BLOCK_ROTATIONS) * BLOCK_ROTATIONS)
    order = np.argsort(~todo, axis=1, kind="stable")     # the cells' points, then the rest centre out
    for size in np.unique(sizes):
        idx = np.flatnonzero(sizes == size)
        points = order[idx, :size]                                        # (n, size)
        cand = rotations[idx[:, None], points]                            # (n, size, 3, 3)
        s = candidate_scores(terms.take(idx), transform, freqs, cand, center_origins_px[idx],
                             lattice.origins, coverage, max_coefficients, kernel)
        part_prior = None if prior is None else (prior[0][idx], prior[1])
        part_origin_prior = None if origin_prior is None else (origin_prior[0][idx], origin_prior[1])
        fine_rank[idx[:, None, None], np.arange(n_origins)[None, :, None], points[:, None, :]] = \
            log_posterior(s, cand, part_prior, likelihood_scale,
                          center_origins_px[idx, None] + lattice.origins[None], part_origin_prior)
        best[idx] = s.reshape(len(idx), -1).max(axis=1)
        blocks.append((len(idx), n_origins, int(size)))
    mean_rotations, origins = posterior_mean_pose(rotations, center_origins_px, lattice.origins, fine_rank)
    v, o = lattice_coordinates(rotations, mean_rotations, center_origins_px[:, None] + lattice.origins[None],
                               origins)
    angles = np.linalg.norm(matrix_to_rotvec(lattice.rotations[0].T @ lattice.rotations), axis=1)
    lengths = np.linalg.norm(lattice.origins, axis=1)
    steps = (angles[angles > 1e-9].min(), lengths[lengths > 1e-9].min())
    fit = laplace_covariance(v, o, fine_rank, steps)
    sigmas = np.stack(pose_sigmas(fit), axis=1)
    measured = np.isfinite(sigmas).all(axis=1) & (sigmas[:, 0] <= SPREAD_REACH * np.degrees(angles.max()))
    # A posterior flat or multimodal within the lattice: at least as uncertain as its radius.
    sigmas = np.where(np.isnan(sigmas), np.array([np.degrees(angles.max()), lengths.max()]), sigmas)
    if polish:
        mean_rotations, origins = polished_poses(mean_rotations, origins, fit, steps[0], angles.max(),
                                                 lengths.max())
    return OversampledPose(PoseEstimate(mean_rotations, origins, best), tuple(blocks), sigmas, measured)


def polished_poses(mean_rotations: np.ndarray, mean_origins_px: np.ndarray, fit: PoseCovariance,
                   step: float, max_angle: float, max_origin_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The poses at the modes of the Laplace fits ``fit`` (a Newton step on the quadratic
    fitted to the lattice's log-posterior, which reaches below the lattice step) for the
    particles whose posterior is narrower than the lattice ``step`` (radians; per-axis
    sigma): rotations ``mean @ R(v*)`` ``(B, 3, 3)`` and origins ``mean + o*`` ``(B, ndim)``
    px. The others keep their lattice means, which sample a wider posterior well (and its
    tails better than a quadratic), as do those whose fit failed or whose mode lies past the
    lattice's radii (``max_angle`` radians, ``max_origin_px``): the quadratic is not trusted
    outside the points it was fitted to."""
    narrow = np.nan_to_num(isotropic_sigma(fit.rotation), nan=np.inf) < step
    ok = (narrow & np.isfinite(fit.rotation_mode).all(axis=1) & np.isfinite(fit.origin_mode).all(axis=1)
          & (np.linalg.norm(np.nan_to_num(fit.rotation_mode), axis=1) <= max_angle)
          & (np.linalg.norm(np.nan_to_num(fit.origin_mode), axis=1) <= max_origin_px))
    rotations, origins = mean_rotations.copy(), mean_origins_px.copy()
    rotations[ok] = mean_rotations[ok] @ rotvec_to_matrix(fit.rotation_mode[ok])
    origins[ok] = mean_origins_px[ok] + fit.origin_mode[ok]
    return rotations, origins
