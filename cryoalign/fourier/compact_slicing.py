"""Central sections from a compact padded spectrum: half the grid, 4 bytes a coefficient.

A real map's spectrum is Hermitian, ``G(-k) = conj(G(k))``, so the ``k_x >= 0`` half holds
all of it; storing each coefficient as two bfloat16 numbers (the upper 16 bits of the
float32 real and imaginary parts, rounded to nearest even) halves it again. A map padded 3
times then takes 14 MB at 64 px instead of 57 MB: trilinear slicing is bound by reading
the grid, and this grid slices 2.4 times faster, faster than the full pad-2 grid
(``benchmarks/bench_projection.py``). The rounding changes a coefficient by at most
``2^-9`` of its real and imaginary parts (0.14% of the sections' norm in a 64-px test);
it suits simulation, where the images get noise anyway, not the refinement's references.

Sections are read as :func:`cryoalign.fourier.slicing.sample_rotated` reads them
(``A^T k``, gridding-corrected map, zero beyond ``r_max``), except at the rims of an
uncropped grid: where the full grid reads ``-n/2 <= k < n/2 - 1`` on each axis (padded-grid
units) and zero beyond, this one reads every ``|k| <= n/2`` (the grid is periodic there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from cryoalign.fourier.cropped import cropped_grid_size, padded_spectrum
from cryoalign.fourier.slicing import (
    central_section_points,
    gridding_corrected,
    rotated_back,
    sample_grid,
    trilinear,
)


@dataclass(frozen=True)
class CompactTransform:
    """The ``k_x >= 0`` half of a :class:`~cryoalign.fourier.slicing.PaddedTransform`.

    ``data`` is uint32 ``(n + 1, n + 1, n//2 + 1)`` ``[z, y, x]``: ``z``, ``y`` from
    ``-n/2`` to ``n/2`` (centred at index ``n//2``; the last plane repeats the first, as the
    spectrum of an uncropped grid is periodic), ``x`` from 0 to ``n/2``; each value packs
    the bfloat16 real part (high 16 bits) and imaginary part (low 16 bits) of a coefficient.
    """

    data: np.ndarray
    box_size: int
    pad: int


def _bfloat16_bits(values: np.ndarray) -> np.ndarray:
    """The upper 16 bits of float32 ``values``, rounded to nearest even, as uint32."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32).astype(np.uint64)
    return ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16).astype(np.uint32)


def compact_transform(volume: np.ndarray, pad: int = 3, max_frequency: float = 0.5) -> CompactTransform:
    """Gridding-correct, pad and transform a map as
    :func:`~cryoalign.fourier.slicing.prepare_transform` does, keeping the ``k_x >= 0`` half
    in bfloat16 pairs."""
    corrected = gridding_corrected(volume, pad)
    d = corrected.shape[0]
    half = padded_spectrum(corrected, pad, cropped_grid_size(d, pad, max_frequency), half=True)
    half = np.pad(half, ((0, 1), (0, 1), (0, 0)), mode="wrap")
    packed = (_bfloat16_bits(half.real) << np.uint32(16)) | _bfloat16_bits(half.imag)
    return CompactTransform(np.ascontiguousarray(packed, dtype=np.uint32), d, pad)


@intrinsic
def _as_float32(typingctx, bits):
    """Reinterpret uint32 bits as a float32."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())
    return types.float32(types.uint32), codegen


@numba.njit(inline="always")
def _unpack(value):
    # (mypy reads the intrinsic's typing signature, not the call numba compiles)
    return np.complex64(complex(_as_float32(value & np.uint32(0xFFFF0000)),  # type: ignore[call-arg]
                                _as_float32(value << np.uint32(16))))  # type: ignore[call-arg]


@numba.njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _sample_compact(grid, rot, points, r2_max, out):
    """out[b, k, p] = trilinear sample of the Hermitian spectrum stored in ``grid`` at
    ``rot[b, k].T @ points[p]`` (padded-grid units); ``k_x < 0`` reads the conjugate at
    ``-k``. A group's ``K`` rotations are sampled point by point, as in
    :func:`cryoalign.fourier.slicing.sample_rotated`."""
    n = grid.shape[0]
    c = (n - 1) // 2
    nx = grid.shape[2]
    for b in numba.prange(rot.shape[0]):
        for p in range(points.shape[0]):
            px, py, pz = points[p, 0], points[p, 1], points[p, 2]
            inside = px * px + py * py + pz * pz <= r2_max
            for k in range(rot.shape[1]):
                if not inside:
                    out[b, k, p] = 0.0
                    continue
                x, y, z = rotated_back(rot[b, k], px, py, pz)
                mirrored = x < 0
                if mirrored:
                    x, y, z = -x, -y, -z
                y, z = y + c, z + c
                x0 = int(x)
                y0 = int(np.floor(y))
                z0 = int(np.floor(z))
                if y0 < 0 or z0 < 0 or x0 >= nx - 1 or y0 >= n - 1 or z0 >= n - 1:
                    out[b, k, p] = 0.0
                    continue
                v = trilinear(_unpack(grid[z0, y0, x0]), _unpack(grid[z0, y0, x0 + 1]),
                              _unpack(grid[z0, y0 + 1, x0]), _unpack(grid[z0, y0 + 1, x0 + 1]),
                              _unpack(grid[z0 + 1, y0, x0]), _unpack(grid[z0 + 1, y0, x0 + 1]),
                              _unpack(grid[z0 + 1, y0 + 1, x0]), _unpack(grid[z0 + 1, y0 + 1, x0 + 1]),
                              np.float32(x - x0), np.float32(y - y0), np.float32(z - z0))
                out[b, k, p] = np.conj(v) if mirrored else v


def sample_compact(transform: CompactTransform, rotations: np.ndarray,
                   frequencies_xyz: np.ndarray, r_max: float = 0.5) -> np.ndarray:
    """:func:`cryoalign.fourier.slicing.sample_rotated` on a compact grid: the map's
    spectrum at particle-frame frequencies ``(P, 3)`` (cycles per pixel) for poses ``(M, 3, 3)``
    (``(M, P)`` complex64) or groups of nearby poses ``(B, K, 3, 3)`` (``(B, K, P)``)."""
    return sample_grid(_sample_compact, transform.data, transform.pad * transform.box_size,
                       rotations, frequencies_xyz, r_max)


def compact_slices(transform: CompactTransform, rotations: np.ndarray,
                   r_max: float = 0.5) -> np.ndarray:
    """Central sections for ``M`` poses ``A`` ``(M, 3, 3)`` (map to particle) as rfft spectra
    ``(M, D, D//2 + 1)`` complex64, zero beyond ``r_max`` cycles per pixel."""
    d = transform.box_size
    return sample_compact(transform, rotations, central_section_points(d), r_max).reshape(-1, d, d // 2 + 1)
