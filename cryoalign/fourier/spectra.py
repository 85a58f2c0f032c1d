"""Rotationally averaged power spectra of cubic maps and images."""

from __future__ import annotations

import numpy as np

from cryoalign.fourier.filters import shell_average
from cryoalign.fourier.frequencies import hermitian_weights
from cryoalign.fourier.transforms import rfft_centered


def power_spectrum(volume: np.ndarray) -> np.ndarray:
    """``(D//2 + 1,)`` mean power ``|F|^2`` (squared density units, unnormalised FFT) per
    integer Fourier shell ``0 .. D//2`` (radius in Fourier pixels) of a cubic map ``(D, D, D)``
    or image ``(D, D)``, centre at ``D//2``; each rfft coefficient counted with its
    Hermitian multiplicity, so shells average the full spectrum."""
    volume = np.asarray(volume, dtype=np.float64)
    spectrum = rfft_centered(volume, volume.ndim)
    return shell_average(np.abs(spectrum) ** 2, volume.shape, hermitian_weights(volume.shape))
