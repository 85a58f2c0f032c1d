"""Symmetric maps: the average of a map over a point group's operators.

``V_sym(r) = (1/|G|) sum_S V(S r)`` for the operators ``S`` of a group
(:mod:`cryoalign.geometry.symmetry`), each ``V(S r)`` by cubic-spline interpolation in real
space (``scipy.ndimage.map_coordinates``, order 3, zero outside the box; rotation centre
``D//2``). An operator that maps the grid onto itself (e.g. 90° about z) is exact, so a
C4-symmetric map comes back unchanged.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates, spline_filter


def symmetrise_map(volume: np.ndarray, operators: np.ndarray) -> np.ndarray:
    """The mean of ``V(S r)`` over ``operators`` ``(|G|, 3, 3)``: ``(D, D, D)`` float32 from a
    ``(D, D, D)`` map ``[z, y, x]``."""
    volume = np.asarray(volume, np.float64)
    operators = np.asarray(operators, np.float64).reshape(-1, 3, 3)
    d = volume.shape[0]
    c = d // 2
    z, y, x = np.indices(volume.shape, dtype=np.float64) - c
    positions = np.stack([x.ravel(), y.ravel(), z.ravel()])            # (3, D^3): x, y, z
    coefficients = spline_filter(volume, order=3, mode="constant")
    total = np.zeros(volume.size)
    for operator in operators:
        moved = operator @ positions + c
        total += map_coordinates(coefficients, moved[::-1], order=3, mode="constant", prefilter=False)
    return (total / len(operators)).reshape(volume.shape).astype(np.float32)
