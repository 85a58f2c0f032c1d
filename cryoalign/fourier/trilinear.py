"""Trilinear reads of a padded spectrum at rotated points: the one sampling kernel.

It reads either of two grids (:func:`sample_grid`): the complex64 centred grid of
:class:`~cryoalign.fourier.slicing.PaddedTransform` (``[z, y, x]``, zero frequency at
``n//2``; reads outside ``0 <= index < n - 1`` are zero) or the packed ``k_x >= 0`` half of
:class:`~cryoalign.fourier.compact_slicing.CompactTransform` (uint32: bfloat16 real part in
the high 16 bits, imaginary part in the low; ``k_x < 0`` reads the conjugate at ``-k``).
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic


@numba.njit(inline="always")
def _rotated_back(a, px, py, pz):
    """``A^T k`` for a pose ``A`` (3, 3) and a particle-frame point ``k``: column ``j`` of
    ``A`` dotted with ``k``."""
    return (a[0, 0] * px + a[1, 0] * py + a[2, 0] * pz,
            a[0, 1] * px + a[1, 1] * py + a[2, 1] * pz,
            a[0, 2] * px + a[1, 2] * py + a[2, 2] * pz)


@numba.njit(inline="always")
def _trilinear(v000, v001, v010, v011, v100, v101, v110, v111, fx, fy, fz):
    """Trilinear blend of the corners ``v[z][y][x]`` of a cell at fractions ``fx, fy, fz``."""
    v00 = v000 * (1 - fx) + v001 * fx
    v01 = v010 * (1 - fx) + v011 * fx
    v10 = v100 * (1 - fx) + v101 * fx
    v11 = v110 * (1 - fx) + v111 * fx
    v0 = v00 * (1 - fy) + v01 * fy
    v1 = v10 * (1 - fy) + v11 * fy
    return v0 * (1 - fz) + v1 * fz


@numba.njit(inline="always")
def _read_complex(grid, x, y, z):
    """The complex64 centred grid at ``(x, y, z)`` (grid units from its centre)."""
    n = grid.shape[0]
    c = n // 2
    x, y, z = x + c, y + c, z + c
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    z0 = int(np.floor(z))
    if x0 < 0 or y0 < 0 or z0 < 0 or x0 >= n - 1 or y0 >= n - 1 or z0 >= n - 1:
        return np.complex64(0.0)
    return np.complex64(_trilinear(grid[z0, y0, x0], grid[z0, y0, x0 + 1],
                                   grid[z0, y0 + 1, x0], grid[z0, y0 + 1, x0 + 1],
                                   grid[z0 + 1, y0, x0], grid[z0 + 1, y0, x0 + 1],
                                   grid[z0 + 1, y0 + 1, x0], grid[z0 + 1, y0 + 1, x0 + 1],
                                   x - x0, y - y0, z - z0))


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


@numba.njit(inline="always")
def _read_packed(grid, x, y, z):
    """The packed Hermitian half grid at ``(x, y, z)`` (grid units from its centre)."""
    n = grid.shape[0]
    c = (n - 1) // 2
    mirrored = x < 0
    if mirrored:
        x, y, z = -x, -y, -z
    y, z = y + c, z + c
    x0 = int(x)
    y0 = int(np.floor(y))
    z0 = int(np.floor(z))
    if y0 < 0 or z0 < 0 or x0 >= grid.shape[2] - 1 or y0 >= n - 1 or z0 >= n - 1:
        return np.complex64(0.0)
    v = _trilinear(_unpack(grid[z0, y0, x0]), _unpack(grid[z0, y0, x0 + 1]),
                   _unpack(grid[z0, y0 + 1, x0]), _unpack(grid[z0, y0 + 1, x0 + 1]),
                   _unpack(grid[z0 + 1, y0, x0]), _unpack(grid[z0 + 1, y0, x0 + 1]),
                   _unpack(grid[z0 + 1, y0 + 1, x0]), _unpack(grid[z0 + 1, y0 + 1, x0 + 1]),
                   np.float32(x - x0), np.float32(y - y0), np.float32(z - z0))
    return np.conj(v) if mirrored else v


@numba.njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _sample(grid, packed, rot, points, r2_max, out):
    """out[b, k, p] = trilinear sample at ``rot[b, k].T @ points[p]`` (grid units) of
    ``packed`` if it is not empty, else of ``grid``. For each point the ``K`` rotations of
    a group are sampled in turn: a particle's nearby candidates read the same grid
    neighbourhood from cache."""
    compact = packed.size > 0
    for b in numba.prange(rot.shape[0]):
        for p in range(points.shape[0]):
            px, py, pz = points[p, 0], points[p, 1], points[p, 2]
            inside = px * px + py * py + pz * pz <= r2_max
            for k in range(rot.shape[1]):
                if not inside:
                    out[b, k, p] = 0.0
                    continue
                x, y, z = _rotated_back(rot[b, k], px, py, pz)
                out[b, k, p] = _read_packed(packed, x, y, z) if compact else _read_complex(grid, x, y, z)


_NO_COMPLEX = np.zeros((0, 0, 0), np.complex64)
_NO_PACKED = np.zeros((0, 0, 0), np.uint32)


def sample_grid(grid: np.ndarray, scale: float, rotations: np.ndarray,
                frequencies_xyz: np.ndarray, r_max: float) -> np.ndarray:
    """Sample ``grid`` (complex64 centred, or uint32 packed half: see the module) at
    ``A^T k`` for poses ``(M, 3, 3)`` (returns ``(M, P)`` complex64) or groups of nearby
    poses ``(B, K, 3, 3)`` (returns ``(B, K, P)``) and frequencies ``(P, 3)`` in cycles per
    pixel (``scale`` grid units each); zero beyond ``r_max``."""
    rotations = np.asarray(rotations, dtype=np.float64)
    grouped = rotations.ndim == 4
    rot = np.ascontiguousarray(rotations if grouped else rotations.reshape(-1, 1, 3, 3))
    points = np.ascontiguousarray(np.asarray(frequencies_xyz, dtype=np.float64) * scale)
    out = np.empty(rot.shape[:2] + (points.shape[0],), dtype=np.complex64)
    packed = grid.dtype == np.uint32
    _sample(_NO_COMPLEX if packed else grid, grid if packed else _NO_PACKED, rot, points,
            float((r_max * scale) ** 2), out)
    return out if grouped else out.reshape(-1, points.shape[0])
