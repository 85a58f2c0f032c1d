"""Central sections from a compact padded spectrum: half the grid, 4 bytes a coefficient.

A real map's spectrum is Hermitian, ``G(-k) = conj(G(k))``, so the ``k_x >= 0`` half holds
all of it; storing each coefficient as two bfloat16 numbers (the upper 16 bits of the
float32 real and imaginary parts, rounded to nearest even) halves it again. A map padded 3
times then takes 14 MB at 64 px instead of 57 MB: trilinear slicing is bound by reading
the grid, and this grid slices 2-2.4 times faster than the complex64 one, about as fast as
the full pad-2 grid (``benchmarks/bench_projection.py``). The rounding changes a coefficient
by at most ``2^-9`` of its real and imaginary parts (0.1-0.2% of the sections' norm);
it suits simulation, where the images get noise anyway, not the refinement's references.

Sections are read as :func:`cryoalign.fourier.slicing.sample_rotated` reads them
(``A^T k``, gridding-corrected map, zero beyond ``r_max``), except at the rims of an
uncropped grid: where the full grid reads ``-n/2 <= k < n/2 - 1`` on each axis (padded-grid
units) and zero beyond, this one reads every ``|k| <= n/2`` (the grid is periodic there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.fourier.cropped import cropped_grid_size, padded_spectrum
from cryoalign.fourier.slicing import central_section_points, gridding_corrected
from cryoalign.fourier.trilinear import sample_grid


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


def sample_compact(transform: CompactTransform, rotations: np.ndarray,
                   frequencies_xyz: np.ndarray, r_max: float = 0.5) -> np.ndarray:
    """:func:`cryoalign.fourier.slicing.sample_rotated` on a compact grid: the map's
    spectrum at particle-frame frequencies ``(P, 3)`` (cycles per pixel) for poses ``(M, 3, 3)``
    (``(M, P)`` complex64) or groups of nearby poses ``(B, K, 3, 3)`` (``(B, K, P)``)."""
    return sample_grid(transform.data, transform.pad * transform.box_size, rotations,
                       frequencies_xyz, r_max)


def compact_slices(transform: CompactTransform, rotations: np.ndarray,
                   r_max: float = 0.5) -> np.ndarray:
    """Central sections for ``M`` poses ``A`` ``(M, 3, 3)`` (map to particle) as rfft spectra
    ``(M, D, D//2 + 1)`` complex64, zero beyond ``r_max`` cycles per pixel."""
    d = transform.box_size
    return sample_compact(transform, rotations, central_section_points(d), r_max).reshape(-1, d, d // 2 + 1)
