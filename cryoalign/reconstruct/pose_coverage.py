"""Fourier coverage of a set of poses: where their central sections fall."""

from __future__ import annotations

import numpy as np

from cryoalign.fourier.slicing import central_section_points
from cryoalign.reconstruct.backproject import Accumulator, insert_spectra, slice_multiplicity


def fourier_coverage(rotations: np.ndarray, box_size: int, r_max: float = 0.5) -> np.ndarray:
    """Summed weights ``(D, D, D//2 + 1)`` (dimensionless; one per section crossing a voxel)
    of unit-weight central sections at the poses ``rotations`` ``(N, 3, 3)`` on the unpadded
    Hermitian half grid ``[z, y, x >= 0]`` (zero frequency at ``D//2`` on z and y), inserted
    as the reconstruction does (:func:`cryoalign.reconstruct.backproject.insert_spectra`)
    up to ``r_max`` cycles per pixel."""
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    acc = Accumulator.empty(box_size, pad=1)
    weights = np.broadcast_to(slice_multiplicity(box_size), (len(rotations), box_size * (box_size // 2 + 1)))
    insert_spectra(acc, rotations, central_section_points(box_size),
                   np.zeros(weights.shape, np.complex64), weights, r_max)
    return acc.summed_weight()
