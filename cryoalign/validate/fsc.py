"""Fourier shell correlation between two maps, and resolution at a threshold.

Shells are integer ``round(|k| D)``, ``0 .. D//2`` (the one shell helper of
:mod:`cryoalign.fourier.frequencies`); frequencies are reported in 1/Å and resolution in
Å. Thresholds: 0.143 between independent half maps, 0.5 against a known truth
(``FSC_truth = sqrt(2 FSC_half / (1 + FSC_half))``, which maps 0.143 to 0.5).
"""

from __future__ import annotations

import numpy as np

from cryoalign.fourier.frequencies import hermitian_weights, rfft_frequencies, shell_index
from cryoalign.fourier.transforms import rfft_centered
from cryoalign.types import FSCCurve


def fsc(map1: np.ndarray, map2: np.ndarray, pixel_size_angstrom: float,
        mask: np.ndarray | None = None, cone_axis: tuple[float, float, float] | None = None,
        cone_half_angle_deg: float = 30.0) -> FSCCurve:
    """FSC of two ``(D, D, D)`` maps (optionally both multiplied by ``mask``), shells 0..D//2.

    With ``cone_axis`` (``(x, y, z)``) only the coefficients within ``cone_half_angle_deg``
    of that axis (either direction) count: a directional FSC, e.g. along z, the beam and
    missing-wedge axis of tomograms, against x."""
    if map1.shape != map2.shape or map1.ndim != 3:
        raise ValueError(f"FSC needs two maps of the same 3D shape, got {map1.shape} and {map2.shape}")
    if mask is not None:
        map1, map2 = map1 * mask, map2 * mask
    a = rfft_centered(np.asarray(map1, dtype=np.float64), 3)
    b = rfft_centered(np.asarray(map2, dtype=np.float64), 3)
    shape = map1.shape
    shells = shell_index(shape)
    n = shape[0] // 2 + 1
    keep = shells < n
    if cone_axis is not None:
        kz, ky, kx = rfft_frequencies(shape)
        axis = np.asarray(cone_axis, dtype=np.float64) / np.linalg.norm(cone_axis)
        radius = np.sqrt(kx ** 2 + ky ** 2 + kz ** 2)
        along = np.abs(kx * axis[0] + ky * axis[1] + kz * axis[2])
        keep &= along >= np.cos(np.radians(cone_half_angle_deg)) * radius
    w = hermitian_weights(shape)[keep]
    s = shells[keep]

    def per_shell(x: np.ndarray) -> np.ndarray:
        return np.bincount(s, x[keep] * w, minlength=n)

    num = per_shell((a * np.conj(b)).real)
    den = np.sqrt(per_shell(np.abs(a) ** 2) * per_shell(np.abs(b) ** 2))
    filled = den > 1e-10 * den.max()         # shells with no signal in either map (e.g. a wedge): 0
    values = np.where(filled, num / np.where(filled, den, 1.0), 0.0)
    freqs = np.arange(n) / (shape[0] * pixel_size_angstrom)
    return FSCCurve(values=values, frequency_per_angstrom=freqs,
                    pixel_size_angstrom=pixel_size_angstrom)


def ssnr_from_half_fsc(half_fsc: np.ndarray, full_map: bool = True) -> np.ndarray:
    """Spectral SNR per shell from a half-map FSC (clamped to [0.001, 0.999], RELION's rule):
    ``FSC/(1-FSC)`` of the combined map, using ``FSC' = 2 FSC / (1 + FSC)`` when ``full_map``."""
    f = np.clip(half_fsc, 0.001, 0.999)
    if full_map:
        f = 2.0 * f / (1.0 + f)
    return f / (1.0 - f)
