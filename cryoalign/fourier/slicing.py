"""Fourier-slice extraction: central sections (and rotated 3D spectra) of a padded map.

The map ``V`` (``(D, D, D)``, ``[z, y, x]``, centre ``D//2``) is divided by the trilinear
gridding kernel, zero-padded ``pad`` times, and transformed once
(:func:`prepare_transform`). A pose ``A`` (map to particle, ``r_p = A r_m``) turns the
particle-frame frequency ``k`` into the map-frame frequency ``A^T k`` (RELION's
``Projector::project`` samples at ``A^-1 (kx, ky, 0)``), where the padded spectrum is
read by trilinear interpolation (:func:`sample_rotated`). A central section
(``k_z = 0``) is the 2D spectrum of the projection along the particle's z axis; a full
3D set of ``k`` gives the rotated map (subtomograms).

Frequencies beyond ``r_max`` (cycles per pixel, default Nyquist 0.5) are set to zero, as
RELION's projector does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numba
import numpy as np

from cryoalign.fourier.cropped import cropped_grid_size, padded_spectrum
from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.fourier.transforms import irfft_centered


@dataclass(frozen=True)
class PaddedTransform:
    """The centred spectrum of a gridding-corrected, zero-padded map.

    ``data`` is complex64 ``(n, n, n)`` ``[z, y, x]`` with zero frequency at index
    ``n//2`` on every axis (``fftshift`` order): the central block of the padded grid of
    ``Dp = pad * box_size`` (``n = Dp``: all of it), one voxel per ``1/Dp`` cycles per pixel.
    """

    data: np.ndarray
    box_size: int
    pad: int


def gridding_correction(box_size: int, pad: int) -> np.ndarray:
    """The trilinear-interpolation apodisation ``prod_i sinc^2(x_i / (pad D))``, ``(D, D, D)``.

    Trilinear interpolation of a spectrum sampled ``pad D`` times per axis multiplies the
    real-space map by this separable function; dividing by it first makes slices unbiased.
    """
    x = np.arange(box_size) - box_size // 2
    s = np.sinc(x / (pad * box_size)) ** 2
    return s[:, None, None] * s[None, :, None] * s[None, None, :]


def gridding_corrected(volume: np.ndarray, pad: int) -> np.ndarray:
    """A cubic map ``(D, D, D)`` divided by :func:`gridding_correction`, float32."""
    volume = np.asarray(volume, dtype=np.float64)
    d = volume.shape[0]
    if volume.shape != (d, d, d):
        raise ValueError(f"volume shape {volume.shape}: expected a cube (D, D, D)")
    return (volume / gridding_correction(d, pad)).astype(np.float32)


def prepare_transform(volume: np.ndarray, pad: int = 2, max_frequency: float = 0.5) -> PaddedTransform:
    """Gridding-correct, zero-pad and Fourier-transform a map for slice extraction.

    Parameters
    ----------
    volume : ``(D, D, D)`` real map, ``[z, y, x]``, rotation centre at ``D//2``.
    pad : padding factor of the transform (RELION's ``--pad``, default 2).
    max_frequency : the highest frequency (cycles per pixel) that will be sampled; the
        transform keeps only the padded grid's central block that holds it
        (:func:`~cryoalign.fourier.cropped.cropped_grid_size`; 0.5: the whole grid), and
        samples beyond the block read as zero.
    """
    corrected = gridding_corrected(volume, pad)
    d = corrected.shape[0]
    spectrum = padded_spectrum(corrected, pad, cropped_grid_size(d, pad, max_frequency))
    return PaddedTransform(data=spectrum, box_size=d, pad=pad)


@numba.njit(inline="always")
def rotated_back(a, px, py, pz):
    """``A^T k`` for a pose ``A`` (3, 3) and a particle-frame point ``k``: column ``j`` of
    ``A`` dotted with ``k``."""
    return (a[0, 0] * px + a[1, 0] * py + a[2, 0] * pz,
            a[0, 1] * px + a[1, 1] * py + a[2, 1] * pz,
            a[0, 2] * px + a[1, 2] * py + a[2, 2] * pz)


@numba.njit(inline="always")
def trilinear(v000, v001, v010, v011, v100, v101, v110, v111, fx, fy, fz):
    """Trilinear blend of the corners ``v[z][y][x]`` of a cell at fractions ``fx, fy, fz``."""
    v00 = v000 * (1 - fx) + v001 * fx
    v01 = v010 * (1 - fx) + v011 * fx
    v10 = v100 * (1 - fx) + v101 * fx
    v11 = v110 * (1 - fx) + v111 * fx
    v0 = v00 * (1 - fy) + v01 * fy
    v1 = v10 * (1 - fy) + v11 * fy
    return v0 * (1 - fz) + v1 * fz


@numba.njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _sample_trilinear(grid, rot, points, r2_max, out):
    """out[b, k, p] = trilinear sample of ``grid`` at ``rot[b, k].T @ points[p]`` (grid
    units). For each point the ``K`` rotations of a group are sampled in turn: a particle's
    nearby candidates read the same grid neighbourhood from cache."""
    n = grid.shape[0]
    c = n // 2
    for b in numba.prange(rot.shape[0]):
        for p in range(points.shape[0]):
            px, py, pz = points[p, 0], points[p, 1], points[p, 2]
            inside = px * px + py * py + pz * pz <= r2_max
            for k in range(rot.shape[1]):
                if not inside:
                    out[b, k, p] = 0.0
                    continue
                x, y, z = rotated_back(rot[b, k], px, py, pz)
                x, y, z = x + c, y + c, z + c
                x0 = int(np.floor(x))
                y0 = int(np.floor(y))
                z0 = int(np.floor(z))
                if x0 < 0 or y0 < 0 or z0 < 0 or x0 >= n - 1 or y0 >= n - 1 or z0 >= n - 1:
                    out[b, k, p] = 0.0
                    continue
                out[b, k, p] = trilinear(grid[z0, y0, x0], grid[z0, y0, x0 + 1],
                                         grid[z0, y0 + 1, x0], grid[z0, y0 + 1, x0 + 1],
                                         grid[z0 + 1, y0, x0], grid[z0 + 1, y0, x0 + 1],
                                         grid[z0 + 1, y0 + 1, x0], grid[z0 + 1, y0 + 1, x0 + 1],
                                         x - x0, y - y0, z - z0)


def sample_rotated(transform: PaddedTransform, rotations: np.ndarray,
                   frequencies_xyz: np.ndarray, r_max: float = 0.5) -> np.ndarray:
    """Sample the map's spectrum at particle-frame frequencies for many poses.

    Parameters
    ----------
    transform : from :func:`prepare_transform`.
    rotations : ``(M, 3, 3)`` poses ``A`` (map to particle coordinates), or ``(B, K, 3, 3)``:
        ``B`` groups of ``K`` nearby poses (a particle's local candidates), sampled point by
        point within each group, which reads the grid from cache.
    frequencies_xyz : ``(P, 3)`` particle-frame frequencies ``(kx, ky, kz)`` in cycles
        per pixel of the unpadded box.
    r_max : coefficients with ``|k| > r_max`` (cycles per pixel) are returned as zero.

    Returns
    -------
    ``(M, P)`` (or ``(B, K, P)``) complex64: the DFT coefficients (unnormalised, centre
    ``D//2`` at index 0) of the map rotated into each particle frame.
    """
    return sample_grid(_sample_trilinear, transform.data, transform.pad * transform.box_size,
                       rotations, frequencies_xyz, r_max)


def sample_grid(kernel: Callable[..., None], grid: np.ndarray, scale: float, rotations: np.ndarray,
                frequencies_xyz: np.ndarray, r_max: float) -> np.ndarray:
    """Run a sampling kernel ``kernel(grid, rotations (B, K, 3, 3), points (P, 3), r2_max,
    out (B, K, P))`` (points and ``r2_max`` in grid units: ``scale`` per cycle per pixel) on
    poses ``(M, 3, 3)`` (returns ``(M, P)``) or groups ``(B, K, 3, 3)`` (returns ``(B, K, P)``)."""
    rotations = np.asarray(rotations, dtype=np.float64)
    grouped = rotations.ndim == 4
    rot = np.ascontiguousarray(rotations if grouped else rotations.reshape(-1, 1, 3, 3))
    points = np.ascontiguousarray(np.asarray(frequencies_xyz, dtype=np.float64) * scale)
    out = np.empty(rot.shape[:2] + (points.shape[0],), dtype=np.complex64)
    kernel(grid, rot, points, float((r_max * scale) ** 2), out)
    return out if grouped else out.reshape(-1, points.shape[0])


def central_section_points(box_size: int) -> np.ndarray:
    """The ``(D * (D//2 + 1), 3)`` frequencies ``(kx, ky, 0)`` of a ``D x D`` rfft grid."""
    ky, kx = rfft_frequencies((box_size, box_size))
    return np.stack([kx.ravel(), ky.ravel(), np.zeros(kx.size)], axis=1)


def volume_points(box_size: int) -> np.ndarray:
    """The ``(D * D * (D//2 + 1), 3)`` frequencies ``(kx, ky, kz)`` of a ``D^3`` rfftn grid."""
    kz, ky, kx = rfft_frequencies((box_size,) * 3)
    return np.stack([kx.ravel(), ky.ravel(), kz.ravel()], axis=1)


def extract_slices(transform: PaddedTransform, rotations: np.ndarray,
                   r_max: float = 0.5) -> np.ndarray:
    """Central sections for ``M`` poses as rfft spectra ``(M, D, D//2 + 1)`` complex64."""
    d = transform.box_size
    out = sample_rotated(transform, rotations, central_section_points(d), r_max)
    return out.reshape(-1, d, d // 2 + 1)


def rotated_spectra(transform: PaddedTransform, rotations: np.ndarray,
                    r_max: float = 0.5) -> np.ndarray:
    """rfftn spectra ``(M, D, D, D//2 + 1)`` of the map rotated into each particle frame."""
    d = transform.box_size
    out = sample_rotated(transform, rotations, volume_points(d), r_max)
    return out.reshape(-1, d, d, d // 2 + 1)


def project(volume: np.ndarray, rotations: np.ndarray, pad: int = 2,
            r_max: float = 0.5) -> np.ndarray:
    """Projections ``(M, D, D)`` of a map along each particle's z axis.

    ``image(x, y) = sum_z V(A^T (x, y, z))``, computed by Fourier slicing; the real-space
    convenience wrapper of :func:`extract_slices`.
    """
    transform = prepare_transform(volume, pad, r_max)
    d = transform.box_size
    return irfft_centered(extract_slices(transform, rotations, r_max), (d, d))


def rotate_volume(volume: np.ndarray, rotation: np.ndarray, pad: int = 2,
                  r_max: float = 0.5) -> np.ndarray:
    """The map seen in a particle frame, ``V_p(r) = V(A^T r)``, ``(D, D, D)`` (Fourier method)."""
    transform = prepare_transform(volume, pad, r_max)
    d = transform.box_size
    return irfft_centered(rotated_spectra(transform, rotation, r_max)[0], (d, d, d))
