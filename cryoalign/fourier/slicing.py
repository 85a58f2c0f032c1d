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

import numpy as np

from cryoalign.fourier.cropped import cropped_grid_size, padded_spectrum
from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.fourier.transforms import irfft_centered
from cryoalign.fourier.trilinear import sample_grid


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
    return sample_grid(transform.data, transform.pad * transform.box_size, rotations,
                       frequencies_xyz, r_max)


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
