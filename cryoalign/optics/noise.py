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


def add_noise_at_snr(clean: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``clean`` plus white Gaussian noise of standard deviation ``sigma``, float32."""
    return (clean + sigma * rng.standard_normal(clean.shape)).astype(np.float32)
