"""Frequency grids of real-to-complex (``rfft``) spectra, the one place they are built.

Spectra are kept in numpy's FFT order (zero frequency at index 0, no ``fftshift``) and
are the transforms of arrays whose rotation centre ``D//2`` was moved to index 0 first
(see :mod:`cryoalign.fourier.transforms`). Frequencies are returned in **cycles per
pixel**; multiply by the box size for integer frequency indices, divide by the pixel
size (Å) for cycles per Å.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=32)
def _rfft_axes(shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    full = [np.fft.fftfreq(n) for n in shape[:-1]]
    last = np.fft.rfftfreq(shape[-1])
    axes = full + [last]
    grids = np.meshgrid(*axes, indexing="ij")
    for g in grids:
        g.setflags(write=False)
    return tuple(grids)


def rfft_frequencies(shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Frequency coordinates of an ``rfftn`` spectrum of a real array of ``shape``.

    Parameters
    ----------
    shape : real-space shape, ``(D, D)`` for images ``[y, x]`` or ``(D, D, D)`` for
        volumes ``[z, y, x]``.

    Returns
    -------
    The coordinate arrays in array-axis order (``(ky, kx)`` or ``(kz, ky, kx)``), each of
    the spectrum's shape ``(..., D//2 + 1)``, in cycles per pixel. Read-only, cached.
    """
    return _rfft_axes(tuple(int(n) for n in shape))


def radial_frequency(shape: tuple[int, ...]) -> np.ndarray:
    """``|k|`` in cycles per pixel on the ``rfftn`` grid of a real array of ``shape``."""
    return np.sqrt(sum(k * k for k in rfft_frequencies(shape)))


def shell_index(shape: tuple[int, ...]) -> np.ndarray:
    """Integer Fourier shell ``round(|k| * D)`` of every ``rfftn`` coefficient (``D = shape[0]``)."""
    return np.rint(radial_frequency(shape) * shape[0]).astype(np.int64)


def hermitian_weights(shape: tuple[int, ...]) -> np.ndarray:
    """Multiplicity of each ``rfftn`` coefficient in the full spectrum (1 or 2).

    Sums over the full spectrum equal sums over the half spectrum weighted by this:
    2 everywhere except the ``kx = 0`` plane and, for even boxes, the ``kx`` Nyquist plane.
    """
    n_last = shape[-1]
    w = np.full(rfft_frequencies(shape)[0].shape, 2.0)
    w[..., 0] = 1.0
    if n_last % 2 == 0:
        w[..., -1] = 1.0
    return w


def centered_frequencies(shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Frequency coordinates of a full, ``fftshift``-ed spectrum (zero at index ``D//2``).

    This is the layout of RELION's 3D CTF / Fourier-weight volumes (``rlnCtfImage``):
    full box, array-axis order, cycles per pixel.
    """
    axes = [np.fft.fftshift(np.fft.fftfreq(n)) for n in shape]
    return tuple(np.meshgrid(*axes, indexing="ij"))
