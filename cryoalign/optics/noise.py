"""Gaussian noise at a stated signal-to-noise ratio.

SNR = (variance of the noise-free particle over the box, CTF and wedge applied, averaged
over the particles) / (noise variance), as the GUIDE defines it; one noise level for
the whole dataset.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

from cryoalign.errors import InputError

#: Noise values drawn from one random stream: value block ``i`` of a dataset (in C order)
#: comes from the ``i``-th child stream of the run's generator
#: (:meth:`numpy.random.Generator.spawn`), so the noise does not depend on how many
#: threads draw it.
NOISE_BLOCK_VALUES = 2 ** 22

#: Values whose per-item variances are taken at once (whole items; bounds the temporaries).
_VARIANCE_CHUNK_VALUES = 2 ** 22


def noise_sigma_for_snr(clean: np.ndarray, snr: float) -> float:
    """Noise standard deviation giving ``snr`` for the particles ``clean`` ``(N, ...)``."""
    if not np.isfinite(snr) or snr <= 0:
        raise InputError(f"snr {snr}: expected a positive finite number")
    flat = clean.reshape(len(clean), -1)
    step = max(1, _VARIANCE_CHUNK_VALUES // max(1, flat.shape[1]))
    variance_sum = sum(float(np.var(flat[i:i + step], axis=1, dtype=np.float64).sum())
                       for i in range(0, len(flat), step))
    return float(np.sqrt(variance_sum / len(flat) / snr))


def add_noise_at_snr(clean: np.ndarray, sigma: float, rng: np.random.Generator,
                     threads: int | None = None) -> np.ndarray:
    """``clean`` plus white Gaussian noise of standard deviation ``sigma``, float32.

    The noise is drawn in float32 by ``threads`` threads (default: numba's thread count),
    block by block of :data:`NOISE_BLOCK_VALUES` values, each block from its own child
    stream of ``rng``: the same values for any number of threads."""
    source = np.ascontiguousarray(clean, dtype=np.float32).reshape(-1)
    out = np.empty(clean.shape, dtype=np.float32)
    flat = out.reshape(-1)
    starts = range(0, flat.size, NOISE_BLOCK_VALUES)
    streams = rng.spawn(len(starts))

    def fill(block: int) -> None:
        sl = slice(starts[block], starts[block] + NOISE_BLOCK_VALUES)
        streams[block].standard_normal(out=flat[sl], dtype=np.float32)
        flat[sl] *= np.float32(sigma)
        flat[sl] += source[sl]

    with ThreadPoolExecutor(max_workers=threads or numba.get_num_threads()) as pool:
        list(pool.map(fill, range(len(starts))))
    return out
