"""Local resolution from band-passed half maps, correlated voxel by voxel (cryoalign's
default, ``--locres-method band``).

Both half maps are whitened by the noise spectrum (the shell mean of ``|F1 - F2|^2``). For
each frequency ``f`` from ``1/worst`` to Nyquist, one Fourier shell apart, let ``P_f`` be
the high-pass that is 1 beyond ``f`` and falls as a raised cosine to 0 at
``(1 - edge_fraction) f``, and ``h_f = P_f * half``. With ``f' = (1 + band_fraction) f``
and a Gaussian window ``G`` of ``smoothing_wavelengths / f`` (standard deviation), the
local band correlation is

    C_f(x) = G*(h1_f h2_f - h1_f' h2_f') / sqrt(G*(h1_f^2 - h1_f'^2) G*(h2_f^2 - h2_f'^2)),

an FSC of the band between ``f`` and ``f'`` (weights ``P_f^2 - P_f'^2``) near ``x``. The
products are of maps filtered by compact high-pass kernels, so the window can be half a
wavelength; a band-passed map is never multiplied by a window, which would spread its
signal over the window's spectrum.

A voxel's local resolution is where ``C_f(x)`` first falls below the correlation the same
band has over the whole mask at the map's global resolution (interpolated between
shells). A map of one resolution reads its global resolution; a domain worse than the
rest reads worse, and one at Nyquist reads Nyquist. On 15-Å domains beside 6-Å density
(``benchmarks/bench_postprocess.py``) this reads 13-14 Å where RELION's windowed FSC
(:mod:`~cryoalign.validate.local_resolution`) reads 9-11 Å.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy import fft as sfft

from cryoalign.fourier.filters import shell_average
from cryoalign.fourier.frequencies import radial_frequency, shell_index
from cryoalign.validate.local_resolution import WORST_RESOLUTION_ANGSTROM, LocalResolution

#: the Gaussian window's standard deviation, in wavelengths of the frequency tested
SMOOTHING_WAVELENGTHS = 0.5
#: the band's width and its high-passes' raised-cosine edge, as fractions of the frequency
BAND_FRACTION = 0.35
EDGE_FRACTION = 0.2


def band_local_resolution(half1: np.ndarray, half2: np.ndarray, pixel_size_angstrom: float,
                          mask: np.ndarray, resolution_angstrom: float,
                          worst_angstrom: float = WORST_RESOLUTION_ANGSTROM,
                          smoothing_wavelengths: float = SMOOTHING_WAVELENGTHS,
                          band_fraction: float = BAND_FRACTION, edge_fraction: float = EDGE_FRACTION,
                          progress: Callable[[int], None] | None = None) -> LocalResolution:
    """Local resolution (Å) of two unmasked ``(D, D, D)`` half maps (module docstring).

    ``mask`` ``(D, D, D)`` in [0, 1] weights the whole map's band correlation;
    ``resolution_angstrom`` is the global (corrected FSC 0.143) resolution. Frequencies run
    from ``1/worst_angstrom`` to Nyquist; ``progress`` is called with 1 per frequency."""
    half1, half2 = (np.asarray(h, dtype=np.float64) for h in (half1, half2))
    shape = half1.shape
    box = shape[0]
    radius = radial_frequency(shape)                                   # cycles per px
    spectra = [sfft.rfftn(h) for h in (half1, half2)]
    noise = shell_average(np.abs(spectra[0] - spectra[1]) ** 2, shape)
    shells = np.minimum(shell_index(shape), noise.size - 1)
    whitening = 1.0 / np.sqrt(np.maximum(noise[shells], 1e-30 * noise.max()))
    spectra = [s * whitening for s in spectra]
    first_shell = max(1.0, box * pixel_size_angstrom / worst_angstrom)
    frequencies = np.arange(first_shell, box / 2 + 1e-9) / box         # cycles per px
    weight = np.asarray(mask, dtype=np.float64)

    def highpassed(f: float) -> list[np.ndarray]:
        passed = 0.5 * (1.0 + np.cos(np.pi * np.clip((f - radius) / (edge_fraction * f), 0.0, 1.0)))
        return [sfft.irfftn(s * passed, s=shape) for s in spectra]

    def band_products(f: float) -> list[np.ndarray]:
        """``[cross, power1, power2]`` of the band from ``f`` to ``(1 + band_fraction) f``."""
        (a1, a2), (b1, b2) = highpassed(f), highpassed((1.0 + band_fraction) * f)
        return [a1 * a2 - b1 * b2, a1 * a1 - b1 * b1, a2 * a2 - b2 * b2]

    def whole_correlation(f: float) -> float:
        cross, power1, power2 = (np.sum(weight * p) for p in band_products(f))
        return float(cross / np.sqrt(max(power1 * power2, 1e-300)))

    f_global = pixel_size_angstrom / resolution_angstrom
    k = int(np.clip(np.searchsorted(frequencies, f_global), 1, len(frequencies) - 1))
    level = float(np.interp(f_global, frequencies[k - 1:k + 1],
                            [whole_correlation(f) for f in frequencies[k - 1:k + 1]]))
    crossing = np.full(shape, frequencies[-1])
    still_above = np.ones(shape, dtype=bool)
    previous = np.full(shape, np.inf)
    for i, f in enumerate(frequencies):
        window = np.exp(-2.0 * (np.pi * smoothing_wavelengths / f * radius) ** 2)
        cross, power1, power2 = (sfft.irfftn(sfft.rfftn(p) * window, s=shape) for p in band_products(f))
        denominator = np.sqrt(np.maximum(power1, 0.0) * np.maximum(power2, 0.0))
        local = cross / np.maximum(denominator, 1e-12 * denominator.max())
        falls = still_above & (local < level)
        if i == 0:
            crossing[falls] = f
        else:
            step = np.clip((previous - level) / np.maximum(previous - local, 1e-12), 0.0, 1.0)
            crossing[falls] = (frequencies[i - 1] + step * (f - frequencies[i - 1]))[falls]
        still_above &= ~falls
        previous = local
        if progress is not None:
            progress(1)
        if not still_above.any():                                      # every voxel has crossed
            break
    volume = pixel_size_angstrom / crossing
    settings = {"smoothing_wavelengths": smoothing_wavelengths, "band_fraction": band_fraction,
                "edge_fraction": edge_fraction, "correlation_level": level,
                "frequencies": len(frequencies)}
    description = (f"band correlation in a Gaussian window of {smoothing_wavelengths:g} wavelength, "
                   f"level {level:.3f} (the whole map's at {resolution_angstrom:.2f} Å)")
    return LocalResolution(volume.astype(np.float32), "band", description, settings)
