"""The M-step's insertion on JAX's device (``--kernel jax``): the sums of
:func:`cryoalign.reconstruct.backproject.insert_spectra`, made in float32 by XLA for one
call's images and added to the float64 accumulator on the host.

Particles are padded to multiples of 32 and coefficients to multiples of 64 (zero values
and weights, which add nothing), so a refinement compiles a few kernels, not one per chunk.
On a GPU the scatter-adds run in parallel in no fixed order, so sums may differ from run
to run in the last float32 bits; the numba kernel's sums are bit-identical for any
thread count.
"""

from __future__ import annotations

import numpy as np

from cryoalign.align.jax_scoring import COEFFICIENT_BUCKET, PARTICLE_BUCKET, bucket_size, padded_to

_KERNEL: list = []


def _kernel():
    """The jitted insertion (built on first use: importing this module needs no JAX)."""
    if not _KERNEL:
        import jax

        from cryoalign.fourier.jax_slicing import insert_trilinear
        _KERNEL.append(jax.jit(insert_trilinear, static_argnums=0))
    return _KERNEL[0]


def insert_spectra_jax(data_grid: np.ndarray, weight_grid: np.ndarray, rotations: np.ndarray,
                       points: np.ndarray, values: np.ndarray, weights: np.ndarray,
                       r2_max: float) -> None:
    """Add ``values`` and ``weights`` ``(N, P)`` inserted at ``A^T k`` (``points`` ``(P, 3)``
    in grid units, rotations ``(N, 3, 3)``) into the half grids ``(n, n, n//2+1)`` in place."""
    n_images, p = values.shape
    bn, bp = bucket_size(n_images, PARTICLE_BUCKET), bucket_size(p, COEFFICIENT_BUCKET)
    rot = padded_to(rotations.astype(np.float32), (bn, 3, 3))        # padded rows insert zeros
    data, weight = _kernel()(data_grid.shape[0], rot, padded_to(points.astype(np.float32), (bp, 3)),
                             padded_to(values.astype(np.complex64), (bn, bp)),
                             padded_to(weights.astype(np.float32), (bn, bp)), np.float32(r2_max))
    data_grid += np.asarray(data)
    weight_grid += np.asarray(weight)
