"""Padded 3D transforms that keep only what is used: the low frequencies of a zero-padded
map, and the central box of the inverse of a cropped spectrum.

A map of ``D^3`` voxels zero-padded to ``Dp^3`` (``Dp = pad D``) has a spectrum of
``Dp^3`` coefficients, but a refinement at resolution ``r`` reads only the ``n^3`` of
them within ``|k| <= r Dp`` (RELION's ``current_size``). Both transforms here run one
axis at a time and drop, after each axis, what the result does not need, so their cost
and memory follow ``n`` and ``D`` rather than ``Dp^3``; they equal the full padded
``fftn`` / ``irfftn`` cropped, to float32 rounding.

Conventions: axes ``[z, y, x]``; a map's centre is voxel ``D//2``, placed at the padded
box's centre ``Dp//2``; a cropped spectrum of size ``n`` has zero frequency at index
``n//2`` (``fftshift`` order) and holds the padded grid's frequencies ``-n/2 .. n/2 - 1``
(in padded-grid units); ``Dp`` and ``n`` are even.
"""

from __future__ import annotations

import numpy as np
from scipy import fft as sfft


def cropped_grid_size(box_size: int, pad: int, max_frequency: float) -> int:
    """The even size ``n <= pad D`` of a padded grid that holds every frequency up to
    ``max_frequency`` (cycles per unpadded pixel) with the neighbours trilinear
    interpolation reads: ``2 ceil(max_frequency pad D) + 4``, at most ``pad D``."""
    dp = pad * box_size
    n = 2 * int(np.ceil(max_frequency * dp - 1e-9)) + 4
    return int(min(dp, n))


def _centred_positions(size: int, period: int) -> np.ndarray:
    """Indices, on an axis of ``period`` samples in FFT order, of the offsets
    ``-size//2 .. size - size//2 - 1`` from index 0."""
    return (np.arange(size) - size // 2) % period


#: Complex values a zero-padded block of columns holds at once (128 MB of complex64).
BLOCK_VALUES = 2 ** 24


def _padded_transform(values: np.ndarray, axis: int, place: np.ndarray, keep: np.ndarray, period: int,
                      transform) -> np.ndarray:
    """``transform`` (``fft`` or ``ifft``) along ``axis`` (0 or 1) of ``values`` set at the
    indices ``place`` of a zero axis of ``period`` samples, keeping the indices ``keep``;
    done in blocks of columns of the last axis, so the padded axis never exists whole."""
    shape = list(values.shape)
    shape[axis] = len(keep)
    out = np.empty(shape, np.complex64)
    other = values.shape[1 - axis]
    step = max(1, BLOCK_VALUES // (period * other))
    index: list = [slice(None)] * 3
    index[axis] = place
    for start in range(0, values.shape[2], step):
        block = values[:, :, start:start + step]
        padded_shape = list(block.shape)
        padded_shape[axis] = period
        padded = np.zeros(padded_shape, np.complex64)
        padded[tuple(index)] = block
        out[:, :, start:start + step] = np.take(transform(padded, axis=axis, workers=-1, overwrite_x=True),
                                                keep, axis=axis)
    return out


def padded_spectrum(volume: np.ndarray, pad: int, size: int, half: bool = False) -> np.ndarray:
    """The central ``(size, size, size)`` complex64 block of the ``fftshift``-ed spectrum of
    ``volume`` ``(D, D, D)`` zero-padded to ``pad D`` on every axis (centre to centre).

    Equals ``fftshift(fftn(ifftshift(padded)))[c - size/2 : c + size/2]`` on each axis
    (``c = pad D / 2``) to float32 rounding. ``half``: only the ``k_x >= 0`` half,
    ``(size, size, size/2 + 1)`` with ``x`` from 0 to ``size/2`` (the rest is its Hermitian
    mirror), in half the time."""
    d = volume.shape[0]
    dp = pad * d
    place = _centred_positions(d, dp)
    keep = _centred_positions(size, dp)
    # x: a real axis, so the rfft gives k >= 0 and k < 0 is its conjugate
    line = np.zeros((d, d, dp), np.float32)
    line[:, :, place] = volume
    rfft_x = sfft.rfft(line, axis=2, workers=-1)
    del line
    if half:
        spectrum = np.ascontiguousarray(rfft_x[:, :, :size // 2 + 1], np.complex64)
    else:
        spectrum = np.empty((d, d, size), np.complex64)
        non_negative = keep <= dp // 2
        spectrum[:, :, non_negative] = rfft_x[:, :, keep[non_negative]]
        spectrum[:, :, ~non_negative] = np.conj(rfft_x[:, :, dp - keep[~non_negative]])
    del rfft_x
    for axis in (1, 0):
        spectrum = _padded_transform(spectrum, axis, place, keep, dp, sfft.fft)
    return spectrum


def central_inverse(spectrum_half: np.ndarray, pad: int, box_size: int) -> np.ndarray:
    """The central ``(D, D, D)`` float32 box of the real inverse of a cropped half spectrum
    ``(n, n, n//2 + 1)`` (``k_x >= 0``; ``z``, ``y`` in ``fftshift`` order) placed in the
    ``pad D`` padded grid (zero elsewhere).

    Equals ``irfftn(ifftshift_zy(padded half grid), s=(pad D,)*3)`` at the voxels
    ``(i - D//2) mod pad D`` (the map's box around the origin) to float32 rounding."""
    n = spectrum_half.shape[0]
    dp = pad * box_size
    place = _centred_positions(n, dp)
    keep = _centred_positions(box_size, dp)
    values = np.asarray(spectrum_half, np.complex64)
    for axis in (0, 1):
        values = _padded_transform(values, axis, place, keep, dp, sfft.ifft)
    lines = sfft.irfft(values, n=dp, axis=2, workers=-1)
    return np.ascontiguousarray(lines[:, :, keep], dtype=np.float32)
