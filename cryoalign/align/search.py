"""Pose search strategies: exhaustive over a shared orientation grid, and local around a pose.

Both return the best (rotation, origin) per particle under
:mod:`cryoalign.align.scoring`'s score. The global search projects each grid orientation
once and scores every particle of the chunk against it in blocks (the score tensor is
reduced to a running maximum, never stored whole); the local search projects each
particle's own candidate rotations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.align.scoring import (FrequencySet, ParticleTerms, score_against_set,
                                     score_per_particle, shift_phases)
from cryoalign.fourier.slicing import PaddedTransform, sample_rotated


@dataclass(frozen=True)
class PoseEstimate:
    """Best pose per particle: rotations ``(B, 3, 3)``, origins ``(B, 2)`` px, scores ``(B,)``."""

    rotations: np.ndarray
    origins_px: np.ndarray
    scores: np.ndarray


def shift_grid(max_shift_px: float, step_px: float) -> np.ndarray:
    """``(S, 2)`` origins on a square lattice of ``step_px`` inside a disc of ``max_shift_px``
    (the centre first)."""
    n = int(np.floor(max_shift_px / step_px + 1e-9))
    g = np.arange(-n, n + 1) * step_px
    x, y = np.meshgrid(g, g, indexing="xy")
    pts = np.stack([x.ravel(), y.ravel()], axis=1)
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= max_shift_px + 1e-9]
    return pts[np.argsort(np.hypot(pts[:, 0], pts[:, 1]), kind="stable")]


def project_set(transform: PaddedTransform, rotations: np.ndarray, freqs: FrequencySet
                ) -> np.ndarray:
    """Reference coefficients ``(M, P)`` complex64 for ``M`` rotations at the scored points."""
    return sample_rotated(transform, rotations, freqs.points)


def global_search(terms: ParticleTerms, grid_rotations: np.ndarray, grid_projections: np.ndarray,
                  origins_px: np.ndarray, freqs: FrequencySet, block: int = 2048) -> PoseEstimate:
    """Exhaustive search over ``M`` shared orientations x ``S`` origins.

    ``grid_projections`` ``(M, P)`` come from :func:`project_set` (once per iteration for
    all particles); ``origins_px`` ``(S, 2)`` are the trial origins.
    """
    phases = shift_phases(freqs, origins_px)
    b = len(terms.data)
    best = np.full(b, -np.inf)
    best_m = np.zeros(b, dtype=np.int64)
    best_s = np.zeros(b, dtype=np.int64)
    for start in range(0, len(grid_projections), block):
        scores = score_against_set(terms, phases, grid_projections[start:start + block])
        flat = scores.reshape(b, -1)
        arg = np.argmax(flat, axis=1)
        value = flat[np.arange(b), arg]
        better = value > best
        s, m = np.divmod(arg, scores.shape[2])
        best[better], best_s[better], best_m[better] = value[better], s[better], m[better] + start
    return PoseEstimate(grid_rotations[best_m], origins_px[best_s], best)


def local_search(terms: ParticleTerms, transform: PaddedTransform, freqs: FrequencySet,
                 centers: np.ndarray, center_origins_px: np.ndarray, rotation_offsets: np.ndarray,
                 origin_offsets_px: np.ndarray) -> PoseEstimate:
    """Search ``K`` rotations ``centers[b] @ rotation_offsets[k]`` x ``S`` origins
    ``center_origins[b] + origin_offsets[s]`` around each particle's current pose."""
    b = len(centers)
    k = len(rotation_offsets)
    rotations = np.einsum("bij,kjl->bkil", centers, rotation_offsets)
    refs = project_set(transform, rotations.reshape(-1, 3, 3), freqs).reshape(b, k, -1)
    origins = center_origins_px[:, None, :] + origin_offsets_px[None]          # (B, S, 2)
    phase = (origins[..., :1] * freqs.points[None, None, :, 0]
             + origins[..., 1:] * freqs.points[None, None, :, 1])
    phases = np.exp(-2j * np.pi * phase).astype(np.complex64)                  # (B, S, P)
    scores = score_per_particle(terms, phases, refs).reshape(b, -1)
    arg = np.argmax(scores, axis=1)
    s, m = np.divmod(arg, k)
    idx = np.arange(b)
    return PoseEstimate(rotations[idx, m], origins[idx, s], scores[idx, arg])
