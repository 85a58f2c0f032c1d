"""Gaussian noise at a stated signal-to-noise ratio.

SNR = (variance of the noise-free particle over the box, CTF and wedge applied, averaged
over the particles) / (noise variance), as the GUIDE defines it; one noise level for
the whole dataset.
"""

from __future__ import annotations

import math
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


def item_variances(clean: np.ndarray) -> np.ndarray:
    """The variance of each item of ``clean`` ``(N, ...)``, ``(N,)`` float64 (chunk by chunk)."""
    flat = clean.reshape(len(clean), -1)
    step = max(1, _VARIANCE_CHUNK_VALUES // max(1, flat.shape[1]))
    return np.concatenate([np.var(flat[i:i + step], axis=1, dtype=np.float64)
                           for i in range(0, len(flat), step)] or [np.zeros(0)])


def sigma_for_snr(mean_signal_variance: float, snr: float) -> float:
    """Noise standard deviation that gives ``snr`` for the mean per-item signal variance
    (sum the :func:`item_variances` with :func:`math.fsum`: exactly rounded, so the same for
    any split of the items)."""
    if not np.isfinite(snr) or snr <= 0:
        raise InputError(f"snr {snr}: expected a positive finite number")
    return float(np.sqrt(mean_signal_variance / snr))


def noise_sigma_for_snr(clean: np.ndarray, snr: float) -> float:
    """Noise standard deviation giving ``snr`` for the particles ``clean`` ``(N, ...)``."""
    return sigma_for_snr(math.fsum(item_variances(clean).tolist()) / len(clean), snr)


def noise_streams(rng: np.random.Generator, n_values: int) -> list[np.random.Generator]:
    """One child stream of ``rng`` per :data:`NOISE_BLOCK_VALUES` values of a dataset of
    ``n_values`` values (block ``i`` holds the C-order values ``i B .. (i+1) B - 1``)."""
    return rng.spawn(-(-n_values // NOISE_BLOCK_VALUES))


def add_noise_block(values: np.ndarray, sigma: float, stream: np.random.Generator) -> None:
    """Add ``sigma`` times white Gaussian noise from ``stream`` to a float32 block in place."""
    noise = stream.standard_normal(values.size, dtype=np.float32)
    noise *= np.float32(sigma)
    values += noise.reshape(values.shape)


def add_noise_at_snr(clean: np.ndarray, sigma: float, rng: np.random.Generator,
                     threads: int | None = None) -> np.ndarray:
    """``clean`` plus white Gaussian noise of standard deviation ``sigma``, float32.

    The noise is drawn in float32 by ``threads`` threads (default: numba's thread count),
    block by block of :data:`NOISE_BLOCK_VALUES` values, each block from its own child
    stream of ``rng`` (:func:`noise_streams`): the same values for any number of threads."""
    out = np.array(clean, dtype=np.float32, order="C", copy=True)
    flat = out.reshape(-1)
    streams = noise_streams(rng, flat.size)

    def fill(block: int) -> None:
        start = block * NOISE_BLOCK_VALUES
        add_noise_block(flat[start:start + NOISE_BLOCK_VALUES], sigma, streams[block])

    with ThreadPoolExecutor(max_workers=threads or numba.get_num_threads()) as pool:
        list(pool.map(fill, range(len(streams))))
    return out
