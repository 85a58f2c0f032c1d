"""Local resolution by windowed FSC (``--locres-method window``): the FSC-0.143
resolution of the half maps seen through a small soft sphere, at points of a regular grid,
spread back onto the voxels (the method and defaults of ``relion_postprocess --locres``).

Each point's window is 1 within ``radius`` of it and falls as a raised cosine to 0 at
``radius + edge``; its FSC is corrected for the window by phase randomisation (both halves
randomised once, beyond ``randomise_at_angstrom``). A voxel's local resolution is the
window-weighted harmonic mean of the resolutions of the points whose windows reach it.

A window multiplies the map, so it spreads each shell's signal over the width of its own
spectrum (3-4 shells for RELION's 37.5-Å window in a 192-Å box): a domain resolved to
15 Å reads as 9-12 Å, as in RELION. Phase randomisation removes the spread of what lies
below the randomisation shell only; the spread of a domain's own signal is real signal to
it (tried: randomising each point again just below its first estimate changes < 0.3 Å).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import ndimage

from cryoalign.fourier.filters import soft_sphere_mask
from cryoalign.types import FSCCurve
from cryoalign.validate.fsc import fsc
from cryoalign.validate.mask_correction import corrected_values, randomise_phases_beyond

#: RELION's --locres_sampling, --locres_randomize_at and --locres_minres (Å)
SAMPLING_ANGSTROM = 25.0
RANDOMISE_AT_ANGSTROM = 25.0
WORST_RESOLUTION_ANGSTROM = 50.0


#: the estimators a :class:`LocalResolution` names as its ``method``: band correlation
#: (:mod:`~cryoalign.validate.band_local_resolution`, the default) and this windowed FSC
METHODS = ("band", "window")


@dataclass(frozen=True)
class LocalResolution:
    """``volume`` ``(D, D, D)``: local resolution (Å) per voxel, 0 where none was measured;
    ``method`` (``"band"`` or ``"window"``), a one-line ``description`` of how it was
    measured, and its ``settings`` (for ``postprocess.json``)."""

    volume: np.ndarray
    method: str
    description: str
    settings: dict


def grid_points(box: int, step_px: int, radius_px: float, mask: np.ndarray | None,
                reach_px: float) -> np.ndarray:
    """``(P, 3)`` sample points ``[z, y, x]`` every ``step_px`` from the box corner, whose
    window lies within the box's inscribed sphere (``|p - D/2| < D/2 - radius_px``) and,
    with a ``mask``, reaches it (within ``reach_px`` of a voxel with mask > 0)."""
    axis = np.arange(0, box, step_px)
    points = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    keep = np.linalg.norm(points - box // 2, axis=1) < box / 2 - radius_px
    if mask is not None:
        distance = ndimage.distance_transform_edt(~(np.asarray(mask) > 0))
        keep &= distance[tuple(points.T)] <= reach_px
    return points[keep]


def local_resolution(half1: np.ndarray, half2: np.ndarray, pixel_size_angstrom: float,
                     rng: np.random.Generator, mask: np.ndarray | None = None,
                     sampling_angstrom: float = SAMPLING_ANGSTROM, radius_angstrom: float | None = None,
                     edge_angstrom: float | None = None,
                     randomise_at_angstrom: float = RANDOMISE_AT_ANGSTROM,
                     worst_angstrom: float = WORST_RESOLUTION_ANGSTROM,
                     progress: Callable[[int], None] | None = None) -> LocalResolution:
    """Local resolution of two unmasked ``(D, D, D)`` half maps (module docstring).

    Points every ``sampling_angstrom``; ``radius_angstrom`` (default half the sampling)
    and ``edge_angstrom`` (default the sampling) shape the window. With a ``mask`` only
    points whose window reaches it are measured. Resolutions are capped at
    ``worst_angstrom``; ``progress`` is called with 1 per point."""
    half1, half2 = (np.asarray(h, dtype=np.float64) for h in (half1, half2))
    box = half1.shape[0]
    radius = 0.5 * sampling_angstrom if radius_angstrom is None else radius_angstrom
    edge = sampling_angstrom if edge_angstrom is None else edge_angstrom
    radius_px, edge_px = radius / pixel_size_angstrom, edge / pixel_size_angstrom
    step = max(1, int(round(sampling_angstrom / pixel_size_angstrom)))
    points = grid_points(box, step, radius_px, mask, radius_px + edge_px)
    shell = int(box * pixel_size_angstrom / randomise_at_angstrom)
    random1, random2 = (randomise_phases_beyond(h, shell, rng) for h in (half1, half2))
    weighted_inverse = np.zeros(half1.shape)
    weight_sum = np.zeros(half1.shape)
    resolutions = np.empty(len(points))
    for i, p in enumerate(points):
        w = soft_sphere_mask(box, radius_px, edge_px, centre=p)
        masked = fsc(half1, half2, pixel_size_angstrom, w)
        randomised = fsc(random1, random2, pixel_size_angstrom, w)
        curve = FSCCurve(corrected_values(masked.values, randomised.values, shell),
                         masked.frequency_per_angstrom, pixel_size_angstrom)
        resolutions[i] = min(curve.resolution_angstrom(0.143), worst_angstrom)
        weighted_inverse += w / resolutions[i]
        weight_sum += w
        if progress is not None:
            progress(1)
    reached = weight_sum > 0
    volume = np.where(reached, weight_sum / np.where(reached, weighted_inverse, 1.0), 0.0)
    settings = {"points": len(points), "sampling_angstrom": sampling_angstrom,
                "window_radius_angstrom": radius, "window_edge_angstrom": edge}
    description = (f"windowed FSC: window {radius:.1f} Å + {edge:.1f} Å edge, every "
                   f"{sampling_angstrom:.1f} Å ({len(points)} points)")
    return LocalResolution(volume.astype(np.float32), "window", description, settings)
