"""Solvent masks made from a map itself: ``relion_mask_create``'s threshold, extension and
soft edge (:func:`threshold_mask`, ``cryoalign mask``), and cryoSPARC's dynamic masking at a
threshold relative to the map's maximum, keeping only sizeable regions (:func:`dynamic_mask`,
refine's references).

:func:`soft_extended_mask` follows ``relion_mask_create``: a voxel joins the extended mask
when a voxel at or above the threshold lies closer than the extension (strictly); outside
it, a voxel at distance ``d < edge`` from the extended mask gets ``0.5 + 0.5 cos(pi d / edge)``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from cryoalign.fourier.filters import fourier_crop, lowpass

#: ``cryoalign mask --auto``'s threshold, as a fraction of the low-passed map's maximum
#: (cryoSPARC's dynamic-mask default), and the smallest region kept (of the largest's size)
AUTO_THRESHOLD_FRACTION = 0.2
MIN_REGION_FRACTION = 0.1


def soft_extended_mask(inside: np.ndarray, pixel_size_angstrom: float, extend_angstrom: float = 0.0,
                       soft_edge_angstrom: float = 0.0) -> np.ndarray:
    """A mask ``(D, D, D)`` float32 in [0, 1]: the boolean region ``inside`` grown by
    ``extend_angstrom`` (shrunk, when negative) and given a raised-cosine edge
    ``soft_edge_angstrom`` wide, as ``relion_mask_create --extend_inimask --width_soft_edge``."""
    inside = np.asarray(inside, dtype=bool)
    if not inside.any():
        return np.zeros(inside.shape, np.float32)
    extend_px, edge_px = extend_angstrom / pixel_size_angstrom, soft_edge_angstrom / pixel_size_angstrom
    if extend_px > 0:
        inside = ndimage.distance_transform_edt(~inside) < extend_px
    elif extend_px < 0:
        inside = ndimage.distance_transform_edt(inside) >= -extend_px   # no outside voxel closer
    if edge_px <= 0 or not inside.any():
        return inside.astype(np.float32)
    distance = ndimage.distance_transform_edt(~inside)          # pixels to the extended mask
    edge = np.where(distance < edge_px, 0.5 + 0.5 * np.cos(np.pi * distance / edge_px), 0.0)
    return edge.astype(np.float32)


def sizeable_regions(inside: np.ndarray, min_region_fraction: float = MIN_REGION_FRACTION) -> np.ndarray:
    """The connected regions of ``inside`` at least ``min_region_fraction`` the size of the
    largest (the separate subunits of an assembly are kept; small noise blobs are not)."""
    labels, n = ndimage.label(inside)
    if n <= 1:
        return np.asarray(inside, dtype=bool)
    sizes = np.asarray(ndimage.sum(inside, labels, index=np.arange(1, n + 1)))
    return np.isin(labels, 1 + np.nonzero(sizes >= min_region_fraction * sizes.max())[0])


def threshold_mask(volume: np.ndarray, pixel_size_angstrom: float, threshold: float,
                   lowpass_angstrom: float | None = None, extend_angstrom: float = 0.0,
                   soft_edge_angstrom: float = 0.0, min_region_fraction: float | None = None) -> np.ndarray:
    """``relion_mask_create``: ``volume`` low-passed to ``lowpass_angstrom`` (``None``: as
    is), the voxels ``>= threshold`` (map units) (with ``min_region_fraction``, only their
    :func:`sizeable_regions`), extended and softened as :func:`soft_extended_mask`.
    ``(D, D, D)`` float32 in [0, 1]."""
    smooth = (np.asarray(volume, dtype=np.float64) if lowpass_angstrom is None
              else lowpass(np.asarray(volume, dtype=np.float64), lowpass_angstrom, pixel_size_angstrom))
    inside = smooth >= threshold
    if min_region_fraction is not None:
        inside = sizeable_regions(inside, min_region_fraction)
    return soft_extended_mask(inside, pixel_size_angstrom, extend_angstrom, soft_edge_angstrom)


def dynamic_mask(volume: np.ndarray, pixel_size_angstrom: float, lowpass_angstrom: float = 15.0,
                 threshold: float = AUTO_THRESHOLD_FRACTION, dilate_angstrom: float = 6.0,
                 edge_angstrom: float = 6.0, min_region_fraction: float = MIN_REGION_FRACTION) -> np.ndarray:
    """A soft mask ``(D, D, D)`` in ``[0, 1]`` around the density of ``volume``.

    The map is low-passed to ``lowpass_angstrom`` and thresholded at ``threshold`` x its
    maximum; the :func:`sizeable_regions` are kept. The mask is 1 within ``dilate_angstrom``
    of them and falls as a raised cosine of that distance over ``edge_angstrom``: one
    distance, measured continuously, not ``relion_mask_create``'s two strict, whole-voxel
    steps, which at 6 Å/px make 6 Å of extension and edge no extension and no edge at all (a
    hard mask). A flat map (nothing or everything above the threshold) gets a mask of ones.

    A map sampled much finer than the low-pass needs is binned first (Fourier crop to
    pixels of about ``lowpass_angstrom / 5``, which hold the low-passed map exactly), and
    the signed distance to the envelope (its boundary midway between inside and outside
    coarse voxels) is interpolated back to the map's voxels: the envelope of a 256-px box
    costs little more than that of a 64-px one.
    """
    box = volume.shape[0]
    coarse = _coarse_box(box, pixel_size_angstrom, lowpass_angstrom)
    pixel = pixel_size_angstrom * box / coarse
    small = np.asarray(volume, dtype=np.float64) if coarse == box else fourier_crop(volume, coarse)
    smooth = lowpass(np.asarray(small, dtype=np.float64), lowpass_angstrom, pixel)
    inside = smooth > threshold * smooth.max()
    if not inside.any() or inside.all():          # a flat map has no envelope: mask nothing
        return np.ones(np.shape(volume), np.float32)
    inside = sizeable_regions(inside, min_region_fraction)
    distance = ndimage.distance_transform_edt(~inside) * pixel   # Å outside the core
    if coarse != box:
        # signed distance to the boundary midway between inside and outside voxels, so
        # that its interpolation between coarse voxels places the boundary without bias;
        # plus half a voxel of the map, as the distance to the nearest inside voxel is there
        depth = ndimage.distance_transform_edt(inside) * pixel
        signed = np.where(inside, 0.5 * pixel - depth, distance - 0.5 * pixel)
        distance = np.maximum(_interpolated(signed.astype(np.float32), box) + 0.5 * pixel_size_angstrom, 0.0)
    beyond = np.clip((distance - dilate_angstrom) / max(edge_angstrom, 1e-9), 0.0, 1.0)
    return (0.5 * (1.0 + np.cos(np.pi * beyond))).astype(np.float32)


def _coarse_box(box_size: int, pixel_size_angstrom: float, lowpass_angstrom: float) -> int:
    """The even box whose pixels are about ``lowpass_angstrom / 5`` (at most ``box_size``)."""
    factor = int(np.floor(lowpass_angstrom / 5.0 / pixel_size_angstrom))
    if factor <= 1:
        return box_size
    return max(2, 2 * int(round(box_size / factor / 2)))


def _interpolated(coarse: np.ndarray, box_size: int) -> np.ndarray:
    """A ``(n, n, n)`` field resampled (trilinear, separable) onto a ``(D, D, D)`` box of the
    same extent, centre ``n//2`` on centre ``D//2`` (clamped at the edges)."""
    n = coarse.shape[0]
    position = np.clip((np.arange(box_size) - box_size // 2) * n / box_size + n // 2, 0, n - 1)
    low = np.minimum(np.floor(position).astype(int), n - 2)
    frac = (position - low).astype(np.float32)
    weights = np.zeros((box_size, n), np.float32)                 # (D, n) interpolation matrix
    weights[np.arange(box_size), low] = 1 - frac
    weights[np.arange(box_size), low + 1] += frac
    along_z = np.tensordot(weights, coarse, axes=(1, 0))                     # (D, n, n)
    along_y = np.einsum("bj,ajk->abk", weights, along_z, optimize=True)      # (D, D, n)
    return (along_y.reshape(-1, n) @ weights.T).reshape(box_size, box_size, box_size)
