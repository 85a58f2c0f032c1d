"""Each half held in the starting reference's frame.

The likelihood does not change when a map and all its poses turn together, so nothing in
the data holds a half map to the frame of the reference it started from: a half whose
first global search came back near random recovers in a frame of its own, and a model
docked in the user's reference no longer fits. :func:`frame_correction` measures how far a
half map has turned from the starting reference (a local rigid registration) and
:func:`turned_back` applies the correction to its poses. Each half is registered onto the
starting reference only, never onto the other half, so the halves stay independent.
"""

from __future__ import annotations

import numpy as np

from cryoalign.align.map_alignment import register_rotation
from cryoalign.geometry.rotations import geodesic_distance_deg
from cryoalign.geometry.symmetry import point_group

#: A half turned by less than this (deg) from the reference is left as it is: below it the
#: correction is within the registration's own scatter, and re-inserting costs an M-step.
FRAME_TOLERANCE_DEG = 0.25

#: How far (deg) a half may have turned and still be found.
FRAME_SEARCH_DEG = 15.0

#: The registration's largest box (px): a 40-px crop holds the frame to ~0.1° (measured on
#: the shipped map turned by a known rotation: docs/refine.md).
FRAME_BOX_PX = 40


def commuting_part(rotation: np.ndarray, symmetry: str) -> np.ndarray:
    """The part of a frame rotation a symmetrised map can take: any rotation for C1, the
    rotation about z nearest ``rotation`` (Frobenius) for C n, the identity for the other
    point groups (their symmetrisation fixes every axis)."""
    group = point_group(symmetry)
    if group.is_trivial:
        return np.asarray(rotation, np.float64)
    if not group.name.startswith("C"):
        return np.eye(3)
    a = np.asarray(rotation, np.float64)
    angle = np.arctan2(a[1, 0] - a[0, 1], a[0, 0] + a[1, 1])
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def frame_correction(half_map: np.ndarray, reference: np.ndarray, pixel_size_angstrom: float,
                     resolution_angstrom: float, symmetry: str = "C1") -> np.ndarray:
    """The rotation ``C`` ``(3, 3)`` that turns ``half_map`` back onto ``reference``'s frame
    (``rotate_map(half_map, C)`` matches it), registered at ``resolution_angstrom`` (at least
    3 px) within :data:`FRAME_SEARCH_DEG`, restricted by :func:`commuting_part`."""
    lowpass = max(float(resolution_angstrom), 3.0 * pixel_size_angstrom)
    found, _ = register_rotation(half_map, reference, pixel_size_angstrom, lowpass,
                                 max_angle_deg=FRAME_SEARCH_DEG, box_max=FRAME_BOX_PX)
    return commuting_part(found, symmetry)


def turned_back(rotations: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """Poses ``A`` ``(..., 3, 3)`` of a map that ``correction`` turns onto the reference, as
    poses of the reference's frame: ``A @ C^T`` (the map ``V(x) = ref(C x)`` seen at ``A`` is
    the reference seen at ``A C^T``)."""
    return np.asarray(rotations) @ np.asarray(correction).T


def correction_angle_deg(correction: np.ndarray) -> float:
    """The angle (deg) of a frame correction."""
    return float(geodesic_distance_deg(correction, np.eye(3)))
