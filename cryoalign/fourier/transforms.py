"""Centred Fourier transforms: the rotation centre ``D//2`` goes to index 0 before the FFT.

With this convention the central-slice theorem holds with no phase ramp, and a real
array's spectrum at zero shift is real for a centrosymmetric object.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import fft as sfft

from cryoalign.fourier.phasors import phasors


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


def phase_shift(spectrum: np.ndarray, shift_px: np.ndarray,
                weights: np.ndarray | None = None) -> np.ndarray:
    """Translate the content of centred rfft spectra by ``shift_px`` (pixels) in real space.

    Parameters
    ----------
    spectrum : ``(N, D, D//2 + 1)`` or ``(N, D, D, D//2 + 1)`` complex spectra of cubic
        boxes of even size ``D``.
    shift_px : ``(N, ndim)`` translations as coordinate vectors ``(x, y[, z])`` in pixels;
        ``out(r) = in(r - shift)``, i.e. multiplication by ``exp(-2 pi i k . shift)``,
        built as a product of one phase vector per axis.
    weights : optional real weights of ``spectrum``'s shape (a CTF), multiplied in the same
        pass.
    """
    shift_px = np.asarray(shift_px, dtype=np.float64)
    n, ndim = shift_px.shape
    if spectrum.ndim != ndim + 1 or len(spectrum) != n:
        raise ValueError(f"spectra {spectrum.shape} and shifts {shift_px.shape}: expected (N, ndim) "
                         "shifts for N spectra of ndim dimensions")
    d = spectrum.shape[-2]
    dtype = np.result_type(spectrum, np.complex64)
    factors = []
    for axis in range(ndim):                       # array axes (z,) y, x
        k = np.fft.rfftfreq(d) if axis == ndim - 1 else np.fft.fftfreq(d)
        coord = ndim - 1 - axis                    # coordinate index: x = 0, y = 1, z = 2
        factors.append(phasors(shift_px[:, coord, None] * k).astype(dtype))
    rows = factors[0]
    for f in factors[1:-1]:                        # (z, y) rows of a 3D spectrum: z-major
        rows = (rows[:, :, None] * f[:, None, :]).reshape(n, -1)
    source = np.ascontiguousarray(spectrum, dtype=dtype)
    out = np.empty(source.shape, dtype)
    shape = (n, rows.shape[1], -1)
    scale = (np.ones((1, 1, 1), np.float32) if weights is None
             else np.ascontiguousarray(weights, dtype=np.float32).reshape(shape))
    _multiply_rows_columns(source.reshape(shape), rows, factors[-1], scale, weights is not None,
                           out.reshape(shape))
    return out


@numba.njit(parallel=True, cache=True, nogil=True)
def _multiply_rows_columns(spectra, rows, columns, weights, weighted, out):
    """``out[n, r, c] = spectra[n, r, c] * rows[n, r] * columns[n, c]``, times
    ``weights[n, r, c]`` if ``weighted``."""
    for i in numba.prange(spectra.shape[0]):
        for r in range(spectra.shape[1]):
            row = rows[i, r]
            for c in range(spectra.shape[2]):
                value = spectra[i, r, c] * (row * columns[i, c])
                out[i, r, c] = value * weights[i, r, c] if weighted else value


def shifted_real(spectrum: np.ndarray, shift_px: np.ndarray,
                 weights: np.ndarray | None = None, workers: int = -1) -> np.ndarray:
    """Real boxes ``(N, D, D[, D])`` of centred rfft spectra translated by ``shift_px`` and
    multiplied by ``weights`` (see :func:`phase_shift`): ``irfft_centered(phase_shift(...))``
    with the centring folded into the phase ramp (a translation by ``D//2``), which saves
    the ``fftshift`` pass."""
    d = spectrum.shape[-2]
    shape = spectrum.shape[1:-1] + (d,)
    centred = phase_shift(spectrum, np.asarray(shift_px, dtype=np.float64) + d // 2, weights)
    axes = tuple(range(-len(shape), 0))
    return sfft.irfftn(centred, s=shape, axes=axes, workers=workers, overwrite_x=True)


def centered_full_to_rfft(weights: np.ndarray, ndim: int = 3) -> np.ndarray:
    """A real, centrosymmetric Fourier weight stored as a full, ``fftshift``-ed box (zero
    frequency at ``D//2``: RELION's ``rlnCtfImage`` layout) on the rfft grid
    ``(..., D, D, D//2 + 1)`` in FFT order."""
    axes = tuple(range(-ndim, 0))
    d = weights.shape[-1]
    return np.fft.ifftshift(weights, axes=axes)[..., : d // 2 + 1]
