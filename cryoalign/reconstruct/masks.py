"""Solvent masks made from a map itself (cryoSPARC's dynamic masking, RELION's
``relion_mask_create``): threshold the map low-passed, dilate, add a soft cosine edge."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from cryoalign.fourier.filters import lowpass


def dynamic_mask(volume: np.ndarray, pixel_size_angstrom: float, lowpass_angstrom: float = 15.0,
                 threshold: float = 0.2, dilate_angstrom: float = 6.0,
                 edge_angstrom: float = 6.0, min_region_fraction: float = 0.1) -> np.ndarray:
    """A soft mask ``(D, D, D)`` in ``[0, 1]`` around the density of ``volume``.

    The map is low-passed to ``lowpass_angstrom`` and thresholded at ``threshold`` x its
    maximum; every connected region at least ``min_region_fraction`` the size of the
    largest is kept (the separate subunits of an assembly are; small noise blobs are not),
    dilated by ``dilate_angstrom`` and given a raised-cosine edge ``edge_angstrom`` wide. A
    flat map (nothing or everything above the threshold) gets a mask of ones.
    """
    smooth = lowpass(np.asarray(volume, dtype=np.float64), lowpass_angstrom, pixel_size_angstrom)
    inside = smooth > threshold * smooth.max()
    if not inside.any() or inside.all():          # a flat map has no envelope: mask nothing
        return np.ones(np.shape(volume), np.float32)
    labels, n = ndimage.label(inside)
    if n > 1:
        sizes = np.asarray(ndimage.sum(inside, labels, index=np.arange(1, n + 1)))
        kept = 1 + np.nonzero(sizes >= min_region_fraction * sizes.max())[0]
        inside = np.isin(labels, kept)
    distance = ndimage.distance_transform_edt(~inside) * pixel_size_angstrom   # Å outside the core
    beyond = np.clip((distance - dilate_angstrom) / max(edge_angstrom, 1e-9), 0.0, 1.0)
    return (0.5 * (1.0 + np.cos(np.pi * beyond))).astype(np.float32)
