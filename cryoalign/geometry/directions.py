"""Viewing directions of poses."""

from __future__ import annotations

import numpy as np


def viewing_directions(rotations: np.ndarray) -> np.ndarray:
    """``(N, 3)`` unit viewing directions ``(x, y, z)`` in map coordinates of the poses
    ``A`` ``(N, 3, 3)`` (map to particle): ``A^T e_z``, the third rows,
    ``(sin tilt cos rot, sin tilt sin rot, cos tilt)`` in RELION ZYZ angles."""
    return np.asarray(rotations)[:, 2, :]
