"""Classes against simulated truth: the best one-to-one class <-> state matching, junk
error rates, and the oracle classifier (the true maps scored at the true poses).

Classes carry arbitrary labels, so a classification is scored after matching each true
state to one class by the assignment that keeps the most particles in their state's class
(:func:`matched_assignment`, the Hungarian algorithm of
:func:`scipy.optimize.linear_sum_assignment` on the confusion matrix). The oracle
(:func:`state_log_likelihoods`) is the ceiling of any classifier of the same images: each
particle goes to the state whose true map, projected at the particle's true pose and
origin and multiplied by its CTF, explains it best under Gaussian noise of a known
spectrum; what it gets wrong, no one can get right.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from cryoalign.align.scoring import frequency_set, particle_terms, shift_phases
from cryoalign.align.search import log_likelihood, project_set
from cryoalign.fourier.slicing import PaddedTransform


@dataclass(frozen=True)
class ClassMatch:
    """A classification matched to the truth.

    ``states`` ``(S,)`` and ``classes`` ``(K,)``: the labels found (sorted);
    ``confusion`` ``(S, K)`` int: particles of state ``states[i]`` put in class
    ``classes[j]``; ``mapping``: state -> its matched class (a state with no class left,
    when ``K < S``, is absent); ``accuracy``: the fraction of the particles in their state's
    class; ``recall``: per state, the fraction of its particles in its class."""

    states: np.ndarray
    classes: np.ndarray
    confusion: np.ndarray
    mapping: dict[int, int]
    accuracy: float
    recall: dict[int, float]


def matched_assignment(assigned: np.ndarray, true: np.ndarray,
                       include: np.ndarray | None = None) -> ClassMatch:
    """Match classes ``assigned`` ``(N,)`` to true states ``true`` ``(N,)`` one to one (the
    module docstring), over the particles ``include`` ``(N,)`` bool (default all; pass
    ``true > 0`` to leave a mixture's junk out)."""
    assigned, true = np.asarray(assigned), np.asarray(true)
    if assigned.shape != true.shape or assigned.ndim != 1:
        raise ValueError(f"assigned {assigned.shape} and true {true.shape}: expected two (N,) arrays")
    if include is not None:
        assigned, true = assigned[np.asarray(include, bool)], true[np.asarray(include, bool)]
    if len(true) == 0:
        raise ValueError("no particle to match")
    states, state_index = np.unique(true, return_inverse=True)
    classes, class_index = np.unique(assigned, return_inverse=True)
    confusion = np.zeros((len(states), len(classes)), dtype=np.int64)
    np.add.at(confusion, (state_index, class_index), 1)
    rows, cols = linear_sum_assignment(confusion, maximize=True)
    mapping = {int(states[r]): int(classes[c]) for r, c in zip(rows, cols)}
    totals = confusion.sum(axis=1)
    matched = dict(zip(rows.tolist(), confusion[rows, cols].tolist()))
    recall = {int(s): matched.get(i, 0) / int(totals[i]) for i, s in enumerate(states)}
    return ClassMatch(states, classes, confusion, mapping,
                      float(confusion[rows, cols].sum() / len(true)), recall)


def junk_error_rates(flagged: np.ndarray, junk_kind: np.ndarray) -> dict[str, float]:
    """The fraction of each kind of image flagged as junk: ``flagged`` ``(N,)`` bool against
    the simulator's ``junk_kind`` ``(N,)`` (``"none"`` for good particles, else the kind).
    Keys: each junk kind present, ``"junk"`` (all junk: the fraction caught) and
    ``"good_flagged"`` (good particles flagged: the false-positive rate); NaN where there
    is no image of that kind."""
    flagged, kind = np.asarray(flagged, dtype=bool), np.asarray(junk_kind).astype(str)
    if flagged.shape != kind.shape:
        raise ValueError(f"flagged {flagged.shape} and junk kinds {kind.shape}: expected the same")

    def rate(mask: np.ndarray) -> float:
        return float(flagged[mask].mean()) if mask.any() else float("nan")

    rates = {str(k): rate(kind == k) for k in np.unique(kind) if k != "none"}
    rates["junk"] = rate(kind != "none")
    rates["good_flagged"] = rate(kind == "none")
    return rates


def white_inv_sigma2(sigma: float, box_size: int) -> np.ndarray:
    """``1/sigma_k^2`` per shell ``(D//2 + 1,)`` of white real-space noise of standard
    deviation ``sigma`` per pixel, for unnormalised DFT coefficients (``sigma_k^2 = D^2 sigma^2``)."""
    return np.full(box_size // 2 + 1, 1.0 / (box_size ** 2 * sigma ** 2))


def state_log_likelihoods(spectra: np.ndarray, ctf: np.ndarray | None, rotations: np.ndarray,
                          origins_px: np.ndarray, transforms: Sequence[PaddedTransform],
                          inv_sigma2: np.ndarray, radius_shells: float | None = None,
                          known_amplitude: bool = True) -> np.ndarray:
    """``(B, S)`` log-likelihood of each particle under each state at one pose.

    ``spectra`` ``(B, D, D//2+1)``: the particles' centred rfft spectra; ``ctf``: their CTFs
    on that grid (``None``: none); ``rotations`` ``(B, 3, 3)`` and ``origins_px`` ``(B, 2)``
    (RELION's sign): the pose to score at; ``transforms``: the states' maps
    (:func:`~cryoalign.fourier.slicing.prepare_transform`); ``inv_sigma2``: ``1/sigma^2`` per
    shell (:func:`white_inv_sigma2`, or a measured spectrum). Every coefficient with
    ``0 < |k| D <= radius_shells`` (default ``D/2``) counts. ``known_amplitude``: the
    Gaussian log-likelihood ``-sum |X - c Y|^2 / sigma^2`` up to a constant, the maps on the
    images' scale (the simulator's truth); otherwise the refinement's, maximised over an
    unknown amplitude (:func:`~cryoalign.align.search.log_likelihood` of the score)."""
    d = spectra.shape[-2]
    freqs = frequency_set(d, d / 2 if radius_shells is None else radius_shells)
    terms = particle_terms(spectra, ctf, inv_sigma2, freqs)
    centred = terms.recentred(np.stack([shift_phases(freqs, o[None])[0] for o in origins_px]))
    out = np.empty((len(spectra), len(transforms)))
    for s, transform in enumerate(transforms):
        y = project_set(transform, np.asarray(rotations)[:, None], freqs)[:, 0]     # (B, P)
        cross = np.einsum("bp,bp->b", centred.data, np.conj(y)).real.astype(np.float64)
        norm = np.einsum("bp,bp->b", centred.ctf2, np.abs(y) ** 2).astype(np.float64)
        if known_amplitude:
            out[:, s] = 2.0 * cross - norm
        else:
            out[:, s] = log_likelihood(cross / np.sqrt(np.maximum(norm, 1e-30)))
    return out


@dataclass(frozen=True)
class OracleResult:
    """The oracle's state per particle ``(N,)`` (1-based) and the log-likelihoods ``(N, S)``."""

    states: np.ndarray
    log_likelihoods: np.ndarray

    def posteriors(self) -> np.ndarray:
        """``(N, S)`` the state posteriors under a flat prior (a softmax of the log-likelihoods)."""
        ll = self.log_likelihoods - self.log_likelihoods.max(axis=1, keepdims=True)
        p = np.exp(ll)
        return p / p.sum(axis=1, keepdims=True)


def oracle_classes(prepare: Callable[[np.ndarray], object], indices: np.ndarray,
                   rotations: np.ndarray, origins_px: np.ndarray,
                   transforms: Sequence[PaddedTransform], inv_sigma2: np.ndarray,
                   chunk_size: int = 512, known_amplitude: bool = True) -> OracleResult:
    """The oracle classifier over the particles ``indices`` ``(N,)`` at their true poses
    (``rotations`` ``(N, 3, 3)``, ``origins_px`` ``(N, 2)``, in the order of ``indices``):
    ``prepare(chunk)`` gives a chunk's ``spectra`` and CTF ``weights`` (a
    :class:`~cryoalign.refinement.particle_data.SingleParticleData`'s ``prepare``), scored
    by :func:`state_log_likelihoods` ``chunk_size`` at a time."""
    indices = np.asarray(indices)
    blocks = []
    for start in range(0, len(indices), chunk_size):
        sl = slice(start, start + chunk_size)
        chunk = prepare(indices[sl])
        blocks.append(state_log_likelihoods(chunk.spectra, chunk.weights,  # type: ignore[attr-defined]
                                            rotations[sl], origins_px[sl], transforms, inv_sigma2,
                                            known_amplitude=known_amplitude))
    ll = np.concatenate(blocks) if blocks else np.zeros((0, len(transforms)))
    return OracleResult(np.argmax(ll, axis=1) + 1, ll)
