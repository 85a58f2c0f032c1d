"""Real-space masks, Fourier low-pass filters and per-shell averages."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cryoalign.fourier.cropped import padded_spectrum
from cryoalign.fourier.frequencies import radial_frequency, shell_index
from cryoalign.fourier.transforms import irfft_centered, rfft_centered


def particle_sphere(box_size: int, pixel_size_angstrom: float, diameter_angstrom: float,
                    ndim: int = 3) -> np.ndarray:
    """The particle's soft sphere (disc for ``ndim=2``): ``diameter_angstrom`` across, a 3-px
    raised-cosine edge outside it, about the box centre: the one mask of the references, the
    half-map FSC, the ab initio maps and the subtomograms' window."""
    return soft_sphere_mask(box_size, 0.5 * diameter_angstrom / pixel_size_angstrom, 3.0, ndim=ndim)


def soft_sphere_mask(box_size: int, radius_px: float, edge_px: float = 3.0,
                     ndim: int = 3, centre: Sequence[float] | None = None) -> np.ndarray:
    """A sphere (or disc, ``ndim=2``) of ``radius_px`` about ``centre`` (pixel indices, in
    array order; default ``D//2`` on every axis) with a raised-cosine edge of ``edge_px``
    pixels outside it; 1 inside, 0 beyond ``radius + edge``."""
    centre = (box_size // 2,) * ndim if centre is None else tuple(centre)
    grids = np.ogrid[tuple(slice(0, box_size) for _ in range(ndim))]
    r = np.sqrt(sum((g - c) ** 2 for g, c in zip(grids, centre)))
    if edge_px <= 0:
        return (r <= radius_px).astype(np.float32)
    t = np.clip((r - radius_px) / edge_px, 0.0, 1.0)
    return (0.5 * (1.0 + np.cos(np.pi * t))).astype(np.float32)


def lowpass(volume: np.ndarray, resolution_angstrom: float, pixel_size_angstrom: float,
            edge_shells: float = 2.0) -> np.ndarray:
    """``volume`` (2D or 3D, cubic) low-passed at ``resolution_angstrom`` with a raised-cosine
    edge ``edge_shells`` Fourier shells wide (centred on the cut-off)."""
    shape = volume.shape
    k_cut = pixel_size_angstrom / resolution_angstrom              # cycles per pixel
    r = radial_frequency(shape) * shape[0]                         # in shells
    t = np.clip((r - k_cut * shape[0]) / edge_shells + 0.5, 0.0, 1.0)
    filt = 0.5 * (1.0 + np.cos(np.pi * t))
    return irfft_centered(rfft_centered(volume, len(shape)) * filt, shape).astype(np.float32)


def shell_average(values: np.ndarray, shape: tuple[int, ...], weights: np.ndarray | None = None,
                  n_shells: int | None = None) -> np.ndarray:
    """Average of rfft-grid ``values`` over each integer Fourier shell ``0 .. D//2``.

    ``weights`` (e.g. :func:`~cryoalign.fourier.frequencies.hermitian_weights`) weight
    each coefficient; shells beyond ``n_shells - 1`` are ignored.
    """
    shells = shell_index(shape)
    n = shape[0] // 2 + 1 if n_shells is None else n_shells
    w = np.ones(shells.shape) if weights is None else weights
    keep = shells < n
    total = np.bincount(shells[keep], (values * w)[keep], minlength=n)
    count = np.bincount(shells[keep], w[keep], minlength=n)
    return total / np.maximum(count, 1e-30)


def fourier_crop(volume: np.ndarray, new_box: int) -> np.ndarray:
    """Downsample a cubic map to ``new_box`` (even) by cropping its spectrum (binning without
    aliasing); the pixel size grows by ``D / new_box`` and the mean density is kept."""
    d = volume.shape[0]
    if new_box % 2 or not 0 < new_box <= d:
        raise ValueError(f"new box {new_box}: expected an even size <= {d}")
    cropped = padded_spectrum(np.asarray(volume, np.float32), 1, new_box)     # the central block
    out = np.fft.fftshift(np.fft.ifftn(np.fft.ifftshift(cropped))).real
    return (out * (new_box / d) ** 3).astype(np.float32)
