"""Gaussian noise at a stated signal-to-noise ratio.

SNR = (variance of the noise-free particle over the box, CTF and wedge applied, averaged
over the particles) / (noise variance), as the GUIDE defines it; one noise level for
the whole dataset.
"""

from __future__ import annotations

import numpy as np

from cryoalign.errors import InputError


def noise_sigma_for_snr(clean: np.ndarray, snr: float) -> float:
    """Noise standard deviation giving ``snr`` for the particles ``clean`` ``(N, ...)``."""
    if not np.isfinite(snr) or snr <= 0:
        raise InputError(f"snr {snr}: expected a positive finite number")
    signal_var = float(np.mean(np.var(clean.reshape(len(clean), -1), axis=1)))
    return float(np.sqrt(signal_var / snr))


def add_noise_at_snr(clean: np.ndarray, sigma: float, rng: np.random.Generator,
                     chunk_size: int = 1024) -> np.ndarray:
    """``clean`` plus white Gaussian noise of standard deviation ``sigma``, float32.

    The noise is drawn ``chunk_size`` items of the first axis at a time, in order: the
    same values as one draw of ``clean.shape``, without its float64 temporaries."""
    out = np.empty(clean.shape, dtype=np.float32)
    for start in range(0, len(clean), chunk_size):
        part = clean[start:start + chunk_size]
        out[start:start + chunk_size] = part + sigma * rng.standard_normal(part.shape)
    return out
