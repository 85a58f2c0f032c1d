"""Centred Fourier transforms: the rotation centre ``D//2`` goes to index 0 before the FFT.

With this convention the central-slice theorem holds with no phase ramp, and a real
array's spectrum at zero shift is real for a centrosymmetric object.
"""

from __future__ import annotations

import numpy as np
from scipy import fft as sfft


def rfft_centered(x: np.ndarray, ndim: int, workers: int = -1) -> np.ndarray:
    """``rfftn`` over the last ``ndim`` axes of ``x`` after moving centre ``D//2`` to 0.

    ``x`` is ``(..., D, D)`` or ``(..., D, D, D)``; the result is complex
    ``(..., D, D//2 + 1)`` (or ``(..., D, D, D//2 + 1)``) in FFT order.
    """
    axes = tuple(range(-ndim, 0))
    return sfft.rfftn(np.fft.ifftshift(x, axes=axes), axes=axes, workers=workers)


def irfft_centered(spectrum: np.ndarray, shape: tuple[int, ...], workers: int = -1) -> np.ndarray:
    """Inverse of :func:`rfft_centered`: real arrays of real-space ``shape`` (last axes)."""
    ndim = len(shape)
    axes = tuple(range(-ndim, 0))
    x = sfft.irfftn(spectrum, s=shape, axes=axes, workers=workers)
    return np.fft.fftshift(x, axes=axes)


def phase_shift(spectrum: np.ndarray, frequencies: tuple[np.ndarray, ...],
                shift_px: np.ndarray) -> np.ndarray:
    """Translate the content of centred spectra by ``shift_px`` (pixels) in real space.

    Parameters
    ----------
    spectrum : ``(N, *grid)`` complex spectra.
    frequencies : coordinate arrays in array-axis order, each broadcastable to ``grid``
        (from :func:`cryoalign.fourier.frequencies.rfft_frequencies`), cycles per pixel.
    shift_px : ``(N, ndim)`` translations as coordinate vectors ``(x, y[, z])`` in pixels;
        ``out(r) = in(r - shift)``, i.e. multiplication by ``exp(-2 pi i k . shift)``.
    """
    shift_px = np.asarray(shift_px, dtype=np.float64)
    ndim = len(frequencies)
    phase = np.zeros((shift_px.shape[0],) + np.broadcast_shapes(*[f.shape for f in frequencies]))
    for axis, k in enumerate(frequencies):          # array axis order: (z,) y, x
        coord = ndim - 1 - axis                      # matching coordinate: x=0, y=1, z=2
        phase = phase + shift_px[:, coord].reshape((-1,) + (1,) * k.ndim) * k
    return spectrum * np.exp(-2j * np.pi * phase).astype(np.result_type(spectrum, np.complex64))
