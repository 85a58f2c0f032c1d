"""Junk: images that no class explains much better than noise does.

The null is measured, not assumed: noise boxes with the particles' own noise model, mask
and CTFs (:func:`~cryoalign.refinement.calibration.prepared_noise`) are searched over the
whole grid and every class, as a particle's first iteration is, at the iteration's
resolution (:func:`noise_best_scores`). A particle's best score over the classes is then
put in units of that null (``z``, :func:`null_z`), and an image is junk when its ``z``
is below both a floor (3: pure noise stays under it) and a fraction (one half) of the
particles' median ``z`` (:func:`junk_flags`): a good particle's ``z`` grows with the box and
the SNR, and an image of something else (a smaller protein, an aggregate) that shares some
low-resolution density with the classes scores part of the way. Junk stays in the
particles STAR (``rlnCryoalignJunk 1``) and goes into no map.
"""

from __future__ import annotations

import numpy as np

from cryoalign.refinement.calibration import prepared_noise
from cryoalign.refinement.estep import ChunkStart, SearchSetup, search_chunk

#: Noise boxes searched per iteration (half against each half's classes).
NOISE_BOXES = 128


def noise_best_scores(data, setups: tuple[tuple[SearchSetup, ...], tuple[SearchSetup, ...]],
                      subsets: np.ndarray, inv_sigma2: np.ndarray, n_boxes: int,
                      rng: np.random.Generator, chunk_size: int = 64) -> np.ndarray:
    """The best score over every class of ``n_boxes`` noise boxes ``(n_boxes,)``: each box
    takes the CTF (and noise group) of a random particle of a half and is searched with
    that half's ``setups`` (one global :class:`~cryoalign.refinement.estep.SearchSetup` per
    class) from the identity and a zero origin."""
    out = []
    for h, half_setups in zip((1, 2), setups):
        members = np.nonzero(subsets == h)[0]
        picked = np.sort(rng.choice(members, min(len(members), n_boxes // 2), replace=False))
        reach = max(s.freqs.reach for s in half_setups)
        for start in range(0, len(picked), chunk_size):
            chunk = picked[start:start + chunk_size]
            prepared = prepared_noise(data, chunk, inv_sigma2, rng, reach)
            begin = ChunkStart(np.tile(np.eye(3), (len(chunk), 1, 1)), np.zeros((len(chunk), data.ndim)),
                               np.zeros(len(chunk)), np.zeros((len(chunk), data.ndim)))
            out.append(np.max([search_chunk(s, prepared, begin).scores for s in half_setups], axis=0))
    return np.concatenate(out)


def null_z(best_scores: np.ndarray, noise_scores: np.ndarray) -> np.ndarray:
    """Each particle's best score ``(N,)`` in units of the noise boxes' ``(M,)``: ``(s - mean)
    / std`` of the null."""
    noise = np.asarray(noise_scores, np.float64)
    return (np.asarray(best_scores, np.float64) - noise.mean()) / max(float(noise.std()), 1e-12)


def junk_threshold(z: np.ndarray, floor: float, median_fraction: float) -> float:
    """The ``z`` below which an image is junk: ``max(floor, median_fraction x median(z))``."""
    return max(float(floor), float(median_fraction) * float(np.median(z)))


def junk_flags(z: np.ndarray, floor: float, median_fraction: float) -> np.ndarray:
    """``(N,)`` bool: the particles whose best-class ``z`` (:func:`null_z`) is below
    :func:`junk_threshold`."""
    return np.asarray(z) < junk_threshold(z, floor, median_fraction)
