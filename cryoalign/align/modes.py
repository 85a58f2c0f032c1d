"""How much of a particle's posterior lies away from its pose: other modes on the global grid.

A local posterior (:mod:`cryoalign.align.pose_uncertainty`) cannot see a second mode far
from the pose, such as a pseudo-symmetric mate 180° away. Here each particle is scored at
every orientation of the global HEALPix grid (the best origin of each, the profile over
origins), and the posterior mass ``exp(beta s^2 / 2)`` is split between the pose's own mode,
within ``near_deg`` of the pose, and the rest of the grid. The result is the probability
that the particle's orientation lies in another mode, and the far mass's median distance.

The own mode is sampled on a ball 8x finer than the grid (:func:`near_ball`,
:func:`near_log_mass`): on the grid itself a sharp mode falls on one to three points, and
the probability, convex in their mass, came out too large (0.026 on average where 0.7% of
the particles lay farther than 22.5°, CFTR at SNR 0.05; 0.23 for 16% at SNR 0.02); with
the ball it is 0.008 and 0.21. Adding only the refined pose's peak to its side made it far
too small (0.099 at SNR 0.02: the other modes are seen only at grid points that miss their
peaks) (``docs/uncertainty.md``).
"""

from __future__ import annotations

import numpy as np

from cryoalign.align.scoring import (
    FrequencySet,
    ParticleTerms,
    ReferenceBlock,
    best_origin_scores,
    shift_phases,
    shifted_particles,
)
from cryoalign.align.search import candidate_scores, log_likelihood
from cryoalign.fourier.slicing import PaddedTransform
from cryoalign.geometry.rotations import euler_to_matrix, matrix_to_rotvec
from cryoalign.geometry.so3_grids import healpix_grid


def near_ball(order: int, near_deg: float) -> tuple[np.ndarray, float]:
    """The rotations ``(K, 3, 3)`` of the HEALPix grid one order finer than ``order`` within
    ``near_deg`` of the identity, and the mass of one of them in units of a point of the
    grid of ``order`` (1/8: each order has 4x the directions and 2x the in-plane angles)."""
    rotations = euler_to_matrix(healpix_grid(order + 1)[0])
    angles = np.degrees(np.linalg.norm(matrix_to_rotvec(rotations), axis=1))
    return rotations[angles <= near_deg], 1.0 / 8.0


def near_log_mass(terms: ParticleTerms, transform: PaddedTransform, freqs: FrequencySet, poses: np.ndarray,
                  center_origins_px: np.ndarray, origins_px: np.ndarray, ball: tuple[np.ndarray, float],
                  likelihood_scale: float, coverage: PaddedTransform | None = None,
                  kernel: str = "numpy") -> np.ndarray:
    """The log posterior mass ``(B,)`` within the ball :func:`near_ball` around each pose
    ``(B, 3, 3)``, in units of one point of the coarser grid (as
    :func:`other_mode_probability` sums it): the ball's rotations scored at the best of the
    origins ``center_origins_px[b] + origins_px`` (px) each, as on the grid. Sampling the
    pose's own mode 8x more finely than the grid does keeps a sharp mode's mass from
    depending on where the grid's points fall around it."""
    offsets, weight = ball
    rotations = np.einsum("bij,kjl->bkil", poses, offsets)
    scores = candidate_scores(terms, transform, freqs, rotations, center_origins_px, origins_px, coverage,
                              kernel=kernel).max(axis=1)                                  # (B, K)
    ll = log_likelihood(np.asarray(scores, np.float64), likelihood_scale)
    top = ll.max(axis=1)
    return top + np.log(np.exp(ll - top[:, None]).sum(axis=1) * weight)


#: The far mass's distances from the pose are binned this finely (degrees) for their median.
FAR_BIN_DEG = 2.5


def other_mode_probability(terms: ParticleTerms, grid_rotations: np.ndarray, grid_projections: ReferenceBlock,
                           origins_px: np.ndarray, freqs: FrequencySet, poses: np.ndarray,
                           likelihood_scale: float, near_deg: float, symmetry_operators: np.ndarray,
                           block: int = 1024, near_log_mass: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """The posterior mass ``(B,)`` of the grid orientations farther than ``near_deg`` from
    each particle's pose ``(B, 3, 3)`` (the nearest of its symmetry mates under
    ``symmetry_operators`` ``(|G|, 3, 3)``, which the grid's asymmetric unit needs), over the
    mass of all grid orientations; and the median angle (degrees, ``(B,)``, to
    :data:`FAR_BIN_DEG`) of that far mass from the pose (NaN where there is none).
    ``terms`` are re-centred on the particles' origins; ``origins_px`` ``(S, ndim)`` are the
    offsets searched at every grid point (as :func:`~cryoalign.align.search.global_search`'s).
    ``near_log_mass`` ``(B,)`` (:func:`near_log_mass`), where given, is the mass near the
    pose in place of the grid points there."""
    b = len(poses)
    shifted = shifted_particles(terms, shift_phases(freqs, origins_px))
    mates = np.einsum("bij,gjk->bgik", poses, symmetry_operators).reshape(b, -1, 9)   # (B, |G|, 9)
    edges = np.arange(near_deg, 180.0 + FAR_BIN_DEG, FAR_BIN_DEG)
    top = np.full(b, -np.inf) if near_log_mass is None else np.asarray(near_log_mass, np.float64)
    near = np.zeros(b) if near_log_mass is None else np.ones(b)     # in units of exp(top)
    far = np.zeros((b, len(edges)))                      # mass per distance bin
    for start in range(0, len(grid_projections), block):
        rot = grid_rotations[start:start + block].reshape(-1, 9)
        value, _ = best_origin_scores(terms, shifted, grid_projections.slice(slice(start, start + block)))
        ll = log_likelihood(np.asarray(value, np.float64), likelihood_scale)            # (Mb, B)
        # cos of the angle from the nearest mate: (tr(G^T A S) - 1) / 2
        cos = (np.max(np.einsum("mk,bgk->mbg", rot, mates), axis=2) - 1.0) / 2.0        # (Mb, B)
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        new_top = np.maximum(top, ll.max(axis=0))
        rescale = np.exp(np.where(np.isfinite(top), top - new_top, -np.inf))
        w = np.exp(ll - new_top[None])
        is_far = angle > near_deg
        near = near * rescale + (0.0 if near_log_mass is not None else np.sum(w * ~is_far, axis=0))
        bins = np.clip(np.searchsorted(edges, angle, side="right") - 1, 0, len(edges) - 1)
        far *= rescale[:, None]
        np.add.at(far, (np.broadcast_to(np.arange(b), bins.shape)[is_far], bins[is_far]), w[is_far])
        top = new_top
    far_total = far.sum(axis=1)
    cumulative = np.cumsum(far, axis=1)
    median_bin = np.argmax(cumulative >= 0.5 * far_total[:, None], axis=1)
    median_deg = np.where(far_total > 0, edges[median_bin] + 0.5 * FAR_BIN_DEG, np.nan)
    return far_total / (near + far_total), np.minimum(median_deg, 180.0)
