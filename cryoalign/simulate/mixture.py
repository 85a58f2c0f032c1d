"""A simulated mixture: particles of ``S`` states (maps) and junk, shuffled.

Junk comes in two kinds: noise boxes (no particle, only the noise) and another, smaller
protein (:func:`junk_blobs` by default, or a map given). Every image gets its own pose,
origin and CTF (a picker's box holds whatever it holds); each particle's truth is its
state, 1..S, or 0 for junk (:data:`TRUE_STATE`) and its kind of junk (:data:`JUNK_KIND`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.density.blobs import GaussianBlobs
from cryoalign.errors import InputError

#: The simulated truth columns (written only by the simulator): the state, 1..S (0: junk)...
TRUE_STATE = "rlnCryoalignTrueState"
#: ... and the kind of junk: one of :data:`JUNK_KINDS`.
JUNK_KIND = "rlnCryoalignJunkKind"
TRUTH_COLUMNS = (TRUE_STATE, JUNK_KIND)
JUNK_KINDS = ("none", "noise", "protein")

#: The default junk protein's integrated density, as a fraction of the states' mean: a
#: protein about a quarter the size (CFTR's 140 kDa -> about 35 kDa).
JUNK_MASS_FRACTION = 0.25


@dataclass(frozen=True)
class MixtureConfig:
    """How many particles of each state (``state_counts``, ``S`` entries), how many noise
    boxes (``junk_noise``) and how many images of the junk protein (``junk_protein``)."""

    state_counts: tuple[int, ...]
    junk_noise: int = 0
    junk_protein: int = 0

    def __post_init__(self) -> None:
        counts = (*self.state_counts, self.junk_noise, self.junk_protein)
        if not self.state_counts or any(int(c) != c or c < 0 for c in counts):
            raise InputError(f"mixture counts {self.state_counts}, junk {self.junk_noise} / "
                             f"{self.junk_protein}: expected one count >= 0 per state, integers")
        if sum(self.state_counts) == 0:
            raise InputError(f"mixture counts {self.state_counts}: expected some good particles")

    @property
    def total(self) -> int:
        return sum(self.state_counts) + self.junk_noise + self.junk_protein

    def sources(self, rng: np.random.Generator) -> np.ndarray:
        """``(N,)`` each image's map, shuffled by ``rng``: ``0..S-1`` a state, ``S`` the junk
        protein, ``-1`` a noise box."""
        s = len(self.state_counts)
        ordered = np.concatenate([np.full(c, k) for k, c in enumerate(self.state_counts)]
                                 + [np.full(self.junk_noise, -1), np.full(self.junk_protein, s)])
        return ordered.astype(np.int64)[rng.permutation(self.total)]


def truth_columns(sources: np.ndarray, n_states: int) -> dict[str, np.ndarray]:
    """The truth columns (:data:`TRUTH_COLUMNS`) of images from ``sources``
    (:meth:`MixtureConfig.sources`) of a mixture of ``n_states`` states."""
    sources = np.asarray(sources)
    good = (sources >= 0) & (sources < n_states)
    kind = np.where(good, "none", np.where(sources < 0, "noise", "protein"))
    return {TRUE_STATE: np.where(good, sources + 1, 0).astype(np.int64), JUNK_KIND: kind}


def junk_blobs(states: list[np.ndarray], rng: np.random.Generator, count: int = 8,
               sigma_px: float = 2.5, extent: float = 0.1) -> np.ndarray:
    """A small blob protein ``(D, D, D)`` float32 (:class:`~cryoalign.density.blobs.GaussianBlobs`,
    ``count`` blobs in a cube of half-width ``extent D``) at the states' box, its
    integrated density :data:`JUNK_MASS_FRACTION` of the states' mean."""
    d = states[0].shape[0]
    volume = GaussianBlobs.random(d, rng, count, sigma_px, extent).volume(d)
    mass = float(np.mean([np.sum(v, dtype=np.float64) for v in states]))
    return (volume * (JUNK_MASS_FRACTION * mass / volume.sum())).astype(np.float32)
