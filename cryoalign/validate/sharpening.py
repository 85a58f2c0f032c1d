"""Sharpening a map for model building: MTF division, FSC weighting, the B-factor from the
Guinier plot, and a low-pass at the resolution (Rosenthal & Henderson, JMB 2003; the steps
and defaults of ``relion_postprocess --auto_bfac``).

The Guinier plot is ``ln`` of the mean Fourier amplitude per integer shell against
``s^2 = 1 / d^2`` (1/Å^2). Amplitudes fall as ``exp(-B s^2 / 4)``, so the B-factor is
4 x the slope of a straight line fitted over a stated range (RELION's default: 10 Å to
Nyquist, over the shells the FSC weighting left non-zero); sharpening multiplies by
``exp(-B s^2 / 4)`` with that (negative) B.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.fourier.filters import lowpass, shell_average
from cryoalign.fourier.frequencies import hermitian_weights, radial_frequency, shell_index
from cryoalign.fourier.transforms import irfft_centered, rfft_centered

#: RELION's ``--autob_lowres``: the lowest resolution (Å) in the B-factor fit
FIT_LOW_RESOLUTION_ANGSTROM = 10.0
#: ``fsc_weights`` zeroes every shell from the first whose FSC is below this (RELION's rule)
FSC_WEIGHT_FLOOR = 1e-4


@dataclass(frozen=True)
class GuinierFit:
    """A straight line ``ln|F| = intercept + slope s^2`` over ``[high, low]`` resolution (Å);
    ``bfactor = 4 slope`` (Å^2); ``r_squared`` of the fit; ``shells`` used."""

    slope: float
    intercept: float
    r_squared: float
    bfactor: float
    low_resolution_angstrom: float
    high_resolution_angstrom: float
    shells: int


@dataclass(frozen=True)
class Sharpened:
    """A sharpened map ``(D, D, D)``, the B-factor applied (Å^2), its fit (``None`` for a
    given B) and the Guinier plots ``(D//2 + 1,)`` before weighting, after the MTF division
    and FSC weighting, and after sharpening, on the axis ``s2_per_angstrom2``."""

    volume: np.ndarray
    bfactor: float
    fit: GuinierFit | None
    s2_per_angstrom2: np.ndarray
    guinier_original: np.ndarray
    guinier_weighted: np.ndarray
    guinier_sharpened: np.ndarray


def guinier_values(spectrum: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """``ln`` of the mean amplitude ``|F|`` of each integer shell ``0 .. D//2`` of an rfft
    ``spectrum`` of a real array of ``shape`` (``nan`` for a shell that is all zero)."""
    mean = shell_average(np.abs(spectrum), shape, hermitian_weights(shape))
    with np.errstate(divide="ignore"):
        return np.where(mean > 0, np.log(np.where(mean > 0, mean, 1.0)), np.nan)


def fit_guinier(s2: np.ndarray, log_amplitude: np.ndarray, low_resolution_angstrom: float,
                high_resolution_angstrom: float) -> GuinierFit:
    """Least-squares line through the finite Guinier points with resolution in
    ``[high_resolution_angstrom, low_resolution_angstrom]``. Raises ``ValueError`` with
    fewer than 3 such points."""
    s2, y = np.asarray(s2, dtype=np.float64), np.asarray(log_amplitude, dtype=np.float64)
    with np.errstate(divide="ignore"):
        resolution = np.where(s2 > 0, 1.0 / np.sqrt(np.where(s2 > 0, s2, 1.0)), np.inf)
    use = np.isfinite(y) & (resolution <= low_resolution_angstrom) & (resolution >= high_resolution_angstrom)
    if use.sum() < 3:
        raise ValueError(f"Guinier fit: {int(use.sum())} shells between {high_resolution_angstrom:.2f} "
                         f"and {low_resolution_angstrom:.2f} Å with signal: expected at least 3")
    x, y = s2[use], y[use]
    slope, intercept = np.polyfit(x, y, 1)
    r = np.corrcoef(x, y)[0, 1]
    return GuinierFit(float(slope), float(intercept), float(r * r), float(4.0 * slope),
                      low_resolution_angstrom, high_resolution_angstrom, int(use.sum()))


def fsc_weights(fsc_values: np.ndarray) -> np.ndarray:
    """Per-shell ``sqrt(2 FSC / (1 + FSC))`` (the expected correlation of the combined map
    with the truth), 0 where the FSC is <= 0 and from the first shell below
    ``FSC_WEIGHT_FLOOR`` on."""
    f = np.asarray(fsc_values, dtype=np.float64)
    weights = np.sqrt(np.clip(2.0 * f / (1.0 + np.maximum(f, 0.0)), 0.0, None))
    below = np.nonzero(f < FSC_WEIGHT_FLOOR)[0]
    if below.size:
        weights[below[0]:] = 0.0
    return weights


def mtf_values(frequency_per_angstrom: np.ndarray, mtf_frequency_per_angstrom: np.ndarray,
               mtf: np.ndarray) -> np.ndarray:
    """The detector's MTF at ``frequency_per_angstrom``, linearly interpolated (the first
    and last values beyond the table's ends)."""
    return np.interp(frequency_per_angstrom, mtf_frequency_per_angstrom, mtf)


def sharpen(volume: np.ndarray, fsc_values: np.ndarray, pixel_size_angstrom: float,
            resolution_angstrom: float, bfactor: float | None = None,
            fit_low_resolution_angstrom: float = FIT_LOW_RESOLUTION_ANGSTROM,
            fit_high_resolution_angstrom: float | None = None,
            mtf: tuple[np.ndarray, np.ndarray] | None = None) -> Sharpened:
    """Sharpen ``volume`` ``(D, D, D)`` (the average of the unmasked half maps): divide by
    the ``mtf`` (``(frequency 1/Å, value)``), weight each shell by :func:`fsc_weights` of
    ``fsc_values`` (the corrected FSC, ``(D//2 + 1,)``), apply ``bfactor`` (``None``: fitted
    to the weighted map's Guinier plot between the fit resolutions, the high one ``None``
    for Nyquist), zero beyond Nyquist and low-pass at ``resolution_angstrom`` (a raised
    cosine 2 shells wide)."""
    volume = np.asarray(volume, dtype=np.float64)
    shape = volume.shape
    d = shape[0]
    spectrum = rfft_centered(volume, 3)
    s = radial_frequency(shape) / pixel_size_angstrom                 # 1/Å, unrounded
    s2_axis = (np.arange(d // 2 + 1) / (d * pixel_size_angstrom)) ** 2
    original = guinier_values(spectrum, shape)
    if mtf is not None:
        spectrum = spectrum / np.maximum(mtf_values(s, *mtf), 1e-6)
    shells = np.minimum(shell_index(shape), d // 2)
    spectrum = spectrum * fsc_weights(fsc_values)[shells] * (shell_index(shape) <= d // 2)
    weighted = guinier_values(spectrum, shape)
    fit = None
    if bfactor is None:
        fit = fit_guinier(s2_axis, weighted, fit_low_resolution_angstrom,
                          fit_high_resolution_angstrom or 2.0 * pixel_size_angstrom)
        bfactor = fit.bfactor
    nyquist = 0.5 / pixel_size_angstrom
    spectrum = spectrum * np.where(s <= nyquist, np.exp(-0.25 * bfactor * s ** 2), 0.0)
    sharpened = guinier_values(spectrum, shape)
    result = lowpass(irfft_centered(spectrum, shape), resolution_angstrom, pixel_size_angstrom)
    return Sharpened(result, float(bfactor), fit, s2_axis, original, weighted, sharpened)
