"""Pose search strategies: exhaustive over a shared orientation grid, and local around a pose.

Both return the best (rotation, origin) per particle under
:mod:`cryoalign.align.scoring`'s score. The global search projects each grid orientation
once and scores every particle of the chunk against it in blocks (the score tensor is
reduced to a running maximum, never stored whole); the local search projects each
particle's own candidate rotations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from cryoalign.align.coverage import sample_coverage
from cryoalign.align.scoring import (
    FrequencySet,
    ParticleTerms,
    ReferenceBlock,
    best_origin_scores,
    score_per_particle,
    shift_phases,
    shifted_particles,
)
from cryoalign.fourier.slicing import PaddedTransform, sample_rotated
from cryoalign.geometry.rotations import mean_rotation


@dataclass(frozen=True)
class PoseEstimate:
    """Best pose per particle: rotations ``(B, 3, 3)``, origins ``(B, ndim)`` px, scores ``(B,)``."""

    rotations: np.ndarray
    origins_px: np.ndarray
    scores: np.ndarray


#: Projected coefficients (particles x rotations x frequencies) a local search scores at
#: once: 2^23 complex64 values are 64 MB per array.
LOCAL_BLOCK_COEFFICIENTS = 2 ** 23


def shift_grid(max_shift_px: float, step_px: float, ndim: int = 2) -> np.ndarray:
    """``(S, ndim)`` origins ``(x, y[, z])`` on a lattice of ``step_px`` inside a disc (ball)
    of ``max_shift_px`` (the centre first)."""
    n = int(np.floor(max_shift_px / step_px + 1e-9))
    g = np.arange(-n, n + 1) * step_px
    pts = np.stack([a.ravel() for a in np.meshgrid(*([g] * ndim), indexing="ij")], axis=1)[:, ::-1]
    radius = np.linalg.norm(pts, axis=1)
    pts = pts[radius <= max_shift_px + 1e-9]
    return pts[np.argsort(np.linalg.norm(pts, axis=1), kind="stable")]


def project_set(transform: PaddedTransform, rotations: np.ndarray, freqs: FrequencySet
                ) -> np.ndarray:
    """Reference coefficients ``(M, P)`` complex64 for ``M`` rotations ``(M, 3, 3)`` at the
    scored points (``(B, K, P)`` for ``B`` groups of ``K`` nearby rotations ``(B, K, 3, 3)``:
    :func:`~cryoalign.fourier.slicing.sample_rotated`)."""
    return sample_rotated(transform, rotations, freqs.points)


def global_search(terms: ParticleTerms, grid_rotations: np.ndarray, grid_projections: ReferenceBlock,
                  origins_px: np.ndarray, freqs: FrequencySet, top_k: int = 1,
                  block: int = 1024, kernel: str = "numpy") -> PoseEstimate:
    """Exhaustive search over ``M`` shared orientations x ``S`` origins, keeping the
    ``top_k`` best orientations per particle (each with its best origin).

    ``grid_projections`` are the grid's projections (:func:`project_set`) in GEMM form
    (:func:`~cryoalign.align.scoring.reference_block`), made once per iteration for all
    particles; ``origins_px`` ``(S, ndim)`` are the trial origins. Returns rotations
    ``(B, K, 3, 3)``, origins ``(B, K, ndim)`` and scores ``(B, K)``, best first.
    ``kernel`` names the scoring kernel (:func:`score_kernel`): ``"numpy"`` (BLAS) or
    ``"jax"`` (XLA: the same code on a GPU when JAX has one).
    """
    best = score_kernel(kernel)
    shifted = shifted_particles(terms, shift_phases(freqs, origins_px))
    b = len(terms.data)
    best_value = np.full((b, top_k), -np.inf)
    best_m = np.zeros((b, top_k), dtype=np.int64)
    best_s = np.zeros((b, top_k), dtype=np.int64)
    for start in range(0, len(grid_projections), block):
        value, arg = best(terms, shifted, grid_projections.slice(slice(start, start + block)))
        _merge_top_k(best_value, best_m, best_s, np.asarray(value), np.asarray(arg), start)
    return PoseEstimate(grid_rotations[best_m], origins_px[best_s], best_value)


@numba.njit(parallel=True, cache=True)
def _merge_top_k(best_value, best_m, best_s, value, origin, start):
    """Merge a block's scores ``value`` ``(Mb, B)`` (orientations ``start + j``, best origin
    ``origin``) into each particle's ``K`` best, kept sorted, in place. A score enters only
    if it beats the ``K``-th, and goes after equal ones: the order of a stable sort of all
    scores seen, best first, earlier orientations first among ties."""
    k = best_value.shape[1]
    for i in numba.prange(best_value.shape[0]):
        for j in range(value.shape[0]):
            v = value[j, i]
            if not v > best_value[i, k - 1]:
                continue
            q = k - 1
            while q > 0 and best_value[i, q - 1] < v:
                best_value[i, q] = best_value[i, q - 1]
                best_m[i, q] = best_m[i, q - 1]
                best_s[i, q] = best_s[i, q - 1]
                q -= 1
            best_value[i, q] = v
            best_m[i, q] = start + j
            best_s[i, q] = origin[j, i]


def score_kernel(name: str):
    """The ``(terms, shifted, references) -> (best scores, origin index)`` kernel called
    ``name``: ``"numpy"`` (:func:`~cryoalign.align.scoring.best_origin_scores`) or ``"jax"``
    (:func:`cryoalign.align.jax_scoring.best_origin_scores_jax`)."""
    if name == "numpy":
        return best_origin_scores
    if name == "jax":
        from cryoalign.align.jax_scoring import best_origin_scores_jax
        return best_origin_scores_jax
    raise ValueError(f"scoring kernel {name!r}: expected 'numpy' or 'jax'")


def log_likelihood(scores: np.ndarray, likelihood_scale: float = 1.0) -> np.ndarray:
    """``beta s^2/2`` of scores ``s`` (clipped at 0): the Gaussian log-likelihood maximised
    over the unknown amplitude, ``beta`` the ``likelihood_scale``
    (:mod:`cryoalign.refinement.calibration`)."""
    return 0.5 * likelihood_scale * np.maximum(scores, 0.0) ** 2


def candidate_scores(terms: ParticleTerms, transform: PaddedTransform, freqs: FrequencySet,
                     rotations: np.ndarray, center_origins_px: np.ndarray, origin_offsets_px: np.ndarray,
                     coverage: PaddedTransform | None = None,
                     max_coefficients: int = LOCAL_BLOCK_COEFFICIENTS, kernel: str = "numpy") -> np.ndarray:
    """Scores ``(B, S, K)`` of each particle at its own rotations ``(B, K, 3, 3)`` and the
    origins ``center_origins[b] + origin_offsets[s]`` (px, ``(B, ndim)`` and ``(S, ndim)``).

    The particle is re-centred on its current origin first, so the ``S`` offset phases
    are shared by the chunk. ``coverage``
    (:func:`cryoalign.align.coverage.coverage_transform`) restricts each score to where the
    rotated reference is measured. Particles are scored in blocks of at most
    ``max_coefficients`` projected coefficients (``block x K x P``), so memory stays
    bounded for 3D searches. ``kernel`` samples and scores with numba and BLAS
    (``"numpy"``) or on JAX's device (``"jax"``,
    :func:`cryoalign.align.jax_scoring.local_scores_jax`)."""
    if kernel not in ("numpy", "jax"):
        raise ValueError(f"scoring kernel {kernel!r}: expected 'numpy' or 'jax'")
    b, k = rotations.shape[:2]
    phases = shift_phases(freqs, origin_offsets_px)
    step = max(1, max_coefficients // (k * len(freqs.flat_index)))
    blocks = []
    for start in range(0, b, step):
        sl = slice(start, start + step)
        centred = terms.take(sl).recentred(shift_phases(freqs, center_origins_px[sl]))
        if kernel == "jax":
            from cryoalign.align.jax_scoring import local_scores_jax
            blocks.append(local_scores_jax(centred, phases, transform, rotations[sl], freqs, coverage))
            continue
        refs = project_set(transform, rotations[sl], freqs)                    # (b, K, P)
        seen = None if coverage is None else sample_coverage(coverage, rotations[sl], freqs.points)
        blocks.append(score_per_particle(centred, phases, refs, seen))
    return np.concatenate(blocks)


def log_posterior(scores: np.ndarray, rotations: np.ndarray,
                  prior: tuple[np.ndarray, float] | None = None, likelihood_scale: float = 1.0,
                  origins_px: np.ndarray | None = None,
                  origin_prior: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """``beta s^2/2 - kappa (1 - cos theta) - |o - o_0|^2 / (2 sigma^2)`` of scores
    ``(B, S, K)`` at rotations ``(B, K, 3, 3)`` and origins ``origins_px`` ``(B, S, ndim)``:
    the log-likelihood (:func:`log_likelihood`) plus, with ``prior = (mean rotations
    (B, 3, 3), kappa)``, a von Mises-Fisher-like prior on SO(3), ``theta`` the angle from the
    particle's prior mean (Gaussian of width ``1/sqrt(kappa)`` radians for small angles),
    and with ``origin_prior = (prior origins o_0 (B, ndim) px, 1 / sigma^2 in px^-2)`` a
    Gaussian prior on the origin (RELION's ``sigma_offset``); ``(B, S, K)``."""
    rank = log_likelihood(scores, likelihood_scale)
    if prior is not None:
        mean, kappa = prior
        cos = (np.einsum("bkij,bij->bk", rotations, mean) - 1.0) / 2.0     # (B, K)
        rank = rank - kappa * (1.0 - cos)[:, None, :]
    if origin_prior is not None:
        if origins_px is None:
            raise ValueError("an origin prior needs the candidates' origins")
        centre, inv_var = origin_prior
        d2 = np.sum((origins_px - centre[:, None, :]) ** 2, axis=2)        # (B, S)
        rank = rank - 0.5 * inv_var * d2[:, :, None]
    return rank


def posterior_mean_pose(rotations: np.ndarray, center_origins_px: np.ndarray,
                        origin_offsets_px: np.ndarray, rank: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The posterior-mean pose of candidates ``rotations[b, k]`` x origins
    ``center_origins[b] + origin_offsets[s]`` with log-weights ``rank`` ``(B, S, K)``
    (``-inf``: no weight): the weighted chordal mean rotation ``(B, 3, 3)`` and the weighted
    mean origin ``(B, ndim)`` (an MMSE estimate)."""
    b = len(rank)
    w = np.exp(rank - rank.reshape(b, -1).max(axis=1)[:, None, None])
    w /= w.sum(axis=(1, 2), keepdims=True)
    origins = center_origins_px + np.einsum("bs,sd->bd", w.sum(axis=2), origin_offsets_px)
    return mean_rotation(rotations, w.sum(axis=1)), origins


def local_search(terms: ParticleTerms, transform: PaddedTransform, freqs: FrequencySet,
                 centers: np.ndarray, center_origins_px: np.ndarray, rotation_offsets: np.ndarray,
                 origin_offsets_px: np.ndarray, keep: int = 1,
                 coverage: PaddedTransform | None = None,
                 max_coefficients: int = LOCAL_BLOCK_COEFFICIENTS,
                 prior: tuple[np.ndarray, float] | None = None,
                 likelihood_scale: float = 1.0, kernel: str = "numpy",
                 origin_prior: tuple[np.ndarray, float] | None = None) -> PoseEstimate:
    """Search ``K`` rotations ``centers[b] @ rotation_offsets[k]`` x ``S`` origins
    ``center_origins[b] + origin_offsets[s]`` around each particle's current pose
    (:func:`candidate_scores`, whose ``coverage``, ``max_coefficients`` and ``kernel`` these
    are).

    Returns the best pose, ``(B, 3, 3)``, ``(B, 2)``, ``(B,)``; with ``keep > 1`` the
    ``keep`` best (rotation, origin) pairs, best first, with a candidate axis:
    ``(B, keep, 3, 3)``, ``(B, keep, 2)``, ``(B, keep)``. ``prior = (mean rotations
    (B, 3, 3), kappa)`` and ``origin_prior = (prior origins (B, ndim), 1 / sigma^2)`` rank
    the candidates by the log-posterior (:func:`log_posterior`, ``beta``:
    ``likelihood_scale``, :mod:`cryoalign.refinement.calibration`); the scores returned
    stay the likelihood scores ``s``.
    """
    b = len(centers)
    rotations = np.einsum("bij,kjl->bkil", centers, rotation_offsets)
    scores = candidate_scores(terms, transform, freqs, rotations, center_origins_px, origin_offsets_px,
                              coverage, max_coefficients, kernel)
    k = len(rotation_offsets)
    flat = scores.reshape(b, -1)
    origins = center_origins_px[:, None, :] + origin_offsets_px[None]          # (B, S, ndim)
    rank = (flat if prior is None and origin_prior is None else
            log_posterior(scores, rotations, prior, likelihood_scale, origins, origin_prior).reshape(b, -1))
    order = np.argsort(-rank, axis=1, kind="stable")[:, :keep]
    s, m = np.divmod(order, k)
    idx = np.arange(b)[:, None]
    est = PoseEstimate(rotations[idx, m], origins[idx, s], np.take_along_axis(flat, order, 1))
    if keep == 1:
        return PoseEstimate(est.rotations[:, 0], est.origins_px[:, 0], est.scores[:, 0])
    return est
