"""The posterior-mean pass with adaptive oversampling (RELION's ``adaptive_oversampling``).

A posterior mean needs the posterior's mass sampled finely wherever there is mass, and
nowhere else. The pass scores a coarse lattice (rotation offsets ``2h`` apart, origins
``2 h_o`` apart) over the whole support, keeps for each particle the coarse rotation cells
holding ``fraction`` of its posterior mass (summed over the origins), and scores only
their children: each coarse cell is a cube of side ``2h`` in rotation-vector space, split
into 8 sub-cubes of side ``h`` whose centres are the children, searched with the children
of every coarse origin (each coarse origin cell split the same way in 2 or 3 dimensions).
The children of all coarse cells are the fine lattice of spacing ``h``, so with
``fraction = 1`` the pass is the full fine search; with a narrow posterior most cells are
skipped, and with a wide one the cost grows towards the full search instead of the
posterior being cut off.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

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
from cryoalign.geometry.rotations import rotvec_to_matrix


@dataclass(frozen=True)
class OversampledLattice:
    """Rotation offsets ``coarse`` ``(Kc, 3, 3)`` and each one's 8 ``children``
    ``(Kc, 8, 3, 3)``; origin offsets ``coarse_origins`` ``(Sc, ndim)`` px and the children
    of all of them, ``fine_origins`` ``(Sc * 2^ndim, ndim)`` px."""

    coarse: np.ndarray
    children: np.ndarray
    coarse_origins: np.ndarray
    fine_origins: np.ndarray


def _corners(ndim: int) -> np.ndarray:
    """The ``2^ndim`` sign vectors ``(+-1, ...)``, ``(2^ndim, ndim)``."""
    return np.array(list(itertools.product((-1.0, 1.0), repeat=ndim)))


def oversampled_lattice(turn: np.ndarray, step_deg: float, half_width_deg: float,
                        shift_step_px: float, shift_radius_px: float, ndim: int = 2) -> OversampledLattice:
    """The lattices of one posterior-mean pass of fine step ``h = step_deg`` over a ball of
    ``half_width_deg`` and fine origin step ``shift_step_px`` over a disc (ball) of
    ``shift_radius_px``: coarse rotation vectors ``2h u`` (``u`` integer, ``|2h u| <=
    half_width``), children ``2h u + (h/2)(+-1, +-1, +-1)``, all turned by ``turn`` (3, 3)
    (applied first: ``turn @ R(v)``, as the local passes' lattices); coarse origins
    ``2 h_o`` apart (:func:`~cryoalign.align.search.shift_grid`) and their children
    ``+- h_o/2`` along each axis."""
    h = np.radians(step_deg)
    n = int(np.floor(half_width_deg / (2 * step_deg) + 1e-9))
    u = np.array(list(itertools.product(range(-n, n + 1), repeat=3)), dtype=float)
    u = u[np.linalg.norm(u, axis=1) <= half_width_deg / (2 * step_deg) + 1e-9]
    u = u[np.argsort(np.linalg.norm(u, axis=1), kind="stable")]
    coarse_v = 2 * h * u                                                  # (Kc, 3)
    child_v = coarse_v[:, None, :] + 0.5 * h * _corners(3)[None]          # (Kc, 8, 3)
    coarse_origins = shift_grid(shift_radius_px, 2 * shift_step_px, ndim)
    fine_origins = (coarse_origins[:, None, :] + 0.5 * shift_step_px * _corners(ndim)[None]).reshape(-1, ndim)
    return OversampledLattice(turn @ rotvec_to_matrix(coarse_v),
                              (turn @ rotvec_to_matrix(child_v.reshape(-1, 3))).reshape(-1, 8, 3, 3),
                              coarse_origins, fine_origins)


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
    ``scores`` are each particle's best fine candidate's) and what was scored: one
    ``(particles, origins, rotations)`` triple per block of equal sizes."""

    estimate: PoseEstimate
    blocks: tuple[tuple[int, int, int], ...]


def oversampled_posterior_mean(terms: ParticleTerms, transform: PaddedTransform, freqs: FrequencySet,
                               centers: np.ndarray, center_origins_px: np.ndarray,
                               lattice: OversampledLattice, fraction: float = 0.999,
                               coverage: PaddedTransform | None = None,
                               prior: tuple[np.ndarray, float] | None = None,
                               likelihood_scale: float = 1.0,
                               max_coefficients: int = LOCAL_BLOCK_COEFFICIENTS,
                               kernel: str = "numpy") -> OversampledPose:
    """Posterior-mean poses around ``centers`` ``(B, 3, 3)`` and ``center_origins_px``
    ``(B, ndim)`` on ``lattice`` (see the module): weights ``exp`` of the log-posterior
    (:func:`~cryoalign.align.search.log_posterior`) over the children of each particle's
    significant coarse cells (:func:`significant_cells`) x all fine origins. Particles are
    scored in blocks of equal numbers of significant cells."""
    b = len(centers)
    coarse = np.einsum("bij,kjl->bkil", centers, lattice.coarse)
    scores = candidate_scores(terms, transform, freqs, coarse, center_origins_px, lattice.coarse_origins,
                              coverage, max_coefficients, kernel)
    rank = log_posterior(scores, coarse, prior, likelihood_scale)        # (B, Sc, Kc)
    w = np.exp(rank - rank.reshape(b, -1).max(axis=1)[:, None, None]).sum(axis=1)
    keep = significant_cells(w / w.sum(axis=1, keepdims=True), fraction)
    counts = keep.sum(axis=1)
    rotations = np.empty((b, 3, 3))
    origins = np.empty(center_origins_px.shape)
    best = np.empty(b)
    blocks = [(b, len(lattice.coarse_origins), len(lattice.coarse))]
    for count in np.unique(counts):
        idx = np.flatnonzero(counts == count)
        cells = np.nonzero(keep[idx])[1].reshape(len(idx), count)      # (n, count), ascending
        fine = np.einsum("bij,bcmjl->bcmil", centers[idx], lattice.children[cells])
        fine = fine.reshape(len(idx), -1, 3, 3)
        s = candidate_scores(terms.take(idx), transform, freqs, fine, center_origins_px[idx],
                             lattice.fine_origins, coverage, max_coefficients, kernel)
        part_prior = None if prior is None else (prior[0][idx], prior[1])
        rank = log_posterior(s, fine, part_prior, likelihood_scale)
        rotations[idx], origins[idx] = posterior_mean_pose(fine, center_origins_px[idx],
                                                           lattice.fine_origins, rank)
        best[idx] = s.reshape(len(idx), -1).max(axis=1)
        blocks.append((len(idx), len(lattice.fine_origins), int(count) * 8))
    return OversampledPose(PoseEstimate(rotations, origins, best), tuple(blocks))
