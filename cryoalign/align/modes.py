"""How much of a particle's posterior lies away from its pose: other modes on the global grid.

A local posterior (:mod:`cryoalign.align.pose_uncertainty`) cannot see a second mode far
from the pose, such as a pseudo-symmetric mate 180° away. Here each particle is scored at
every orientation of the global HEALPix grid (the best origin of each, the profile over
origins), and the posterior mass ``exp(beta s^2 / 2)`` is split between the grid points
within ``near_deg`` of the pose and the rest. The result is the probability that the
particle's orientation lies in another mode. Both sides are sampled on the same grid: adding
the refined pose itself to its own side (its peak, where the other modes are seen only at
grid points that miss theirs) made the probability too small, 0.099 on average where 16.5%
of the particles lay farther than 22.5° (CFTR, SNR 0.02); on the grid alone it is 0.24, and
0.7% of the particles below 0.01 are that far (``docs/uncertainty.md``).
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
from cryoalign.align.search import log_likelihood


def other_mode_probability(terms: ParticleTerms, grid_rotations: np.ndarray, grid_projections: ReferenceBlock,
                           origins_px: np.ndarray, freqs: FrequencySet, poses: np.ndarray,
                           likelihood_scale: float, near_deg: float, symmetry_operators: np.ndarray,
                           block: int = 1024) -> np.ndarray:
    """The posterior mass ``(B,)`` of the grid orientations farther than ``near_deg`` from
    each particle's pose ``(B, 3, 3)`` (the nearest of its symmetry mates under
    ``symmetry_operators`` ``(|G|, 3, 3)``, which the grid's asymmetric unit needs), over the
    mass of all grid orientations. ``terms`` are re-centred on the particles' origins; ``origins_px``
    ``(S, ndim)`` are the offsets searched at every grid point (as
    :func:`~cryoalign.align.search.global_search`'s)."""
    b = len(poses)
    shifted = shifted_particles(terms, shift_phases(freqs, origins_px))
    mates = np.einsum("bij,gjk->bgik", poses, symmetry_operators).reshape(b, -1, 9)   # (B, |G|, 9)
    cos_near = np.cos(np.radians(near_deg))
    top = np.full(b, -np.inf)                            # running maximum, for stable sums
    near, far = np.zeros(b), np.zeros(b)
    for start in range(0, len(grid_projections), block):
        rot = grid_rotations[start:start + block].reshape(-1, 9)
        value, _ = best_origin_scores(terms, shifted, grid_projections.slice(slice(start, start + block)))
        ll = log_likelihood(np.asarray(value, np.float64), likelihood_scale)            # (Mb, B)
        # cos of the angle from the nearest mate: (tr(G^T A S) - 1) / 2
        cos = (np.max(np.einsum("mk,bgk->mbg", rot, mates), axis=2) - 1.0) / 2.0        # (Mb, B)
        new_top = np.maximum(top, ll.max(axis=0))
        rescale = np.exp(np.where(np.isfinite(top), top - new_top, -np.inf))
        w = np.exp(ll - new_top[None])
        near = near * rescale + np.sum(w * (cos >= cos_near), axis=0)
        far = far * rescale + np.sum(w * (cos < cos_near), axis=0)
        top = new_top
    return far / (near + far)
