"""Trilinear slice sampling and insertion in JAX: the operations of
:func:`cryoalign.fourier.slicing.sample_rotated` and
:func:`cryoalign.reconstruct.backproject.insert_spectra` as traceable functions, for
kernels that XLA compiles for the CPU or, when JAX has one, a GPU.

Both take the centred grid's size ``n`` (zero frequency at ``n//2``), rotations ``A``
(map to particle) and particle-frame points in grid units; a point beyond ``sqrt(r2_max)``
or the grid's edge reads as 0 (sampling) or is dropped (insertion), as in the numba kernels.
Importing this module imports JAX: the kernels that use it import it when first built.
"""

from __future__ import annotations

import jax.numpy as jnp


def map_frame(rotations, points):
    """``A^T k``: ``(..., P, 3)`` map-frame points of particle-frame ``points`` ``(P, 3)``
    for rotations ``(..., 3, 3)``."""
    return jnp.einsum("...ji,pj->...pi", rotations, points)


def corners(frac):
    """The eight trilinear neighbours of points with fractional offsets ``frac`` ``(..., 3)``
    ``(x, y, z)``: ``(dx, dy, dz, weight)`` for each."""
    fx, fy, fz = frac[..., 0], frac[..., 1], frac[..., 2]
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                yield dx, dy, dz, (fz if dz else 1 - fz) * (fy if dy else 1 - fy) * (fx if dx else 1 - fx)


def sample_trilinear(grid, rotations, points, r2_max):
    """``(..., P)`` trilinear samples of the centred ``(n, n, n)`` ``grid`` ``[z, y, x]`` at
    ``A^T k`` for rotations ``(..., 3, 3)`` and points ``(P, 3)`` ``(kx, ky, kz)``."""
    n = grid.shape[0]
    q = map_frame(rotations, points) + n // 2
    base = jnp.floor(q)
    frac = q - base
    i0 = base.astype(jnp.int32)
    x0, y0, z0 = i0[..., 0], i0[..., 1], i0[..., 2]
    inside = ((jnp.sum(points ** 2, axis=1) <= r2_max)
              & (x0 >= 0) & (y0 >= 0) & (z0 >= 0) & (x0 < n - 1) & (y0 < n - 1) & (z0 < n - 1))
    x0, y0, z0 = (jnp.where(inside, a, 0) for a in (x0, y0, z0))
    flat = grid.reshape(-1)
    value = 0.0
    for dx, dy, dz, w in corners(frac):
        value = value + w * flat[((z0 + dz) * n + y0 + dy) * n + x0 + dx]
    return jnp.where(inside, value, 0.0).astype(grid.dtype)


def insert_trilinear(n, rotations, points, values, weights, r2_max):
    """The half-grid sums ``(n, n, n//2+1)`` complex and real of inserting ``values`` and
    ``weights`` ``(N, P)`` at ``A^T k`` (points ``(P, 3)``, grid units): a point with
    ``x < 0`` goes in at ``-A^T k``, conjugated (the Hermitian half), split over its eight
    neighbours."""
    nh = n // 2 + 1
    q = map_frame(rotations, points)                                   # (N, P, 3)
    flip = q[..., 0] < 0
    q = jnp.where(flip[..., None], -q, q) + jnp.array([0.0, n // 2, n // 2], q.dtype)
    values = jnp.where(flip, jnp.conj(values), values)
    keep = jnp.sum(points ** 2, axis=1) <= r2_max
    base = jnp.floor(q)
    frac = q - base
    i0 = base.astype(jnp.int32)
    data = jnp.zeros(n * n * nh, values.dtype)
    weight = jnp.zeros(n * n * nh, weights.dtype)
    for dx, dy, dz, w in corners(frac):
        x, y, z = i0[..., 0] + dx, i0[..., 1] + dy, i0[..., 2] + dz
        ok = keep & (x < nh) & (y >= 0) & (y < n) & (z >= 0) & (z < n)
        w = jnp.where(ok, w, 0.0)
        index = jnp.where(ok, (z * n + y) * nh + x, 0).reshape(-1)
        data = data.at[index].add((values * w).reshape(-1))
        weight = weight.at[index].add((weights * w).reshape(-1))
    return data.reshape(n, n, nh), weight.reshape(n, n, nh)
