"""The particles' origins as the searches start from them, and the prior that holds them.

RELION centres every translation search on the particle's current origin, and the input
STAR's origins are the first centres (its ``--offset_range`` / ``--offset_step`` are
relative). A Gaussian prior around the origins the particles came with (RELION's
``sigma_offset``), its width re-estimated from the refined origins after every iteration,
keeps them from wandering over the global iterations.
"""

from __future__ import annotations

import numpy as np

from cryoalign.types import ParticleSet


def input_origins_px(particles: ParticleSet, ndim: int) -> np.ndarray:
    """The origins the particles came with ``(N, ndim)``, in pixels (zeros where the STAR has none)."""
    return np.asarray(particles.origins_angstrom, dtype=np.float64)[:, :ndim] / particles.pixel_size_angstrom


def offset_sigma_px(origins_px: np.ndarray, input_origins: np.ndarray, step_px: float) -> float:
    """The width of the origin prior (px, per axis): the root-mean-square distance of the
    origins ``(N, ndim)`` from those the particles came with, at least half an origin step
    (RELION re-estimates its ``sigma_offset`` from the refined offsets the same way)."""
    d2 = np.sum((np.asarray(origins_px) - input_origins) ** 2, axis=1)
    return float(max(np.sqrt(np.mean(d2) / origins_px.shape[1]), 0.5 * step_px))
