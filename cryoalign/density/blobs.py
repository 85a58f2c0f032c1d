"""A map of isotropic Gaussian blobs, whose projections are known exactly.

A blob ``a exp(-|r - c|^2 / 2 s^2)`` projects along any axis to the 2D Gaussian
``a sqrt(2 pi) s exp(-|rho - c'|^2 / 2 s^2)`` about its rotated centre ``c'``: the exact
line integrals against which a projector's error is measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GaussianBlobs:
    """Blobs of common width ``sigma_px`` (pixels) with ``amplitudes`` ``(B,)`` at
    ``centres_px`` ``(B, 3)`` ``(x, y, z)`` in pixels from the box centre ``D//2``."""

    centres_px: np.ndarray
    amplitudes: np.ndarray
    sigma_px: float = 2.0

    @classmethod
    def random(cls, box_size: int, rng: np.random.Generator, count: int = 12,
               sigma_px: float = 2.0, extent: float = 14 / 64) -> "GaussianBlobs":
        """``count`` blobs, amplitudes in [0.5, 1.5), centres in a cube of half-width
        ``extent * box_size`` pixels."""
        centres = rng.uniform(-extent * box_size, extent * box_size, (count, 3))
        return cls(centres, rng.uniform(0.5, 1.5, count), sigma_px)

    def _sum(self, coordinates: list[np.ndarray], centres: np.ndarray, scale: float) -> np.ndarray:
        total = np.zeros(coordinates[0].shape)
        for amplitude, centre in zip(self.amplitudes, centres):
            r2 = sum((q - c) ** 2 for q, c in zip(coordinates, centre))
            total += scale * amplitude * np.exp(-r2 / (2 * self.sigma_px ** 2))
        return total

    def volume(self, box_size: int) -> np.ndarray:
        """The map ``(D, D, D)`` ``[z, y, x]`` float64, sampled at the voxel centres."""
        z, y, x = np.meshgrid(*(np.arange(box_size) - box_size // 2,) * 3, indexing="ij")
        return self._sum([x, y, z], self.centres_px, 1.0)

    def projections(self, rotations: np.ndarray, box_size: int) -> np.ndarray:
        """Exact projections ``(M, D, D)`` ``[y, x]`` along the particle z axis for poses
        ``A`` ``(M, 3, 3)`` (map to particle, ``r_p = A r_m``)."""
        y, x = np.meshgrid(*(np.arange(box_size) - box_size // 2,) * 2, indexing="ij")
        scale = float(np.sqrt(2 * np.pi) * self.sigma_px)
        return np.stack([self._sum([x, y], self.centres_px @ a.T, scale)
                         for a in np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)])
