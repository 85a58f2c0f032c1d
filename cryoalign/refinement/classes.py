"""Class posteriors of a K-class refinement (3D classification), as pure functions on arrays.

Each particle ``i`` is searched against every class ``k``; its class evidence ``L_ik`` is
the Gaussian log-likelihood of its best pose in that class against the other half's map of
the class (:func:`cryoalign.refinement.class_iteration.cross_half_terms`), at one
amplitude per class (:func:`class_log_evidence`). The class posteriors (RELION's
``pdf_class`` prior times the evidence, ``convertAllSquaredDifferencesToWeights``) are
tempered early in the run by a *class similarity* ``s`` (cryoSPARC's): the evidence
differences count ``(1 - s)`` times, with ``s`` annealed to 0, so that the first, still
noisy, maps cannot pull every particle into one class (:func:`class_posteriors`,
:func:`similarity_at`). A class that falls below a share of the particles is re-seeded
from a random half of the largest (:func:`reseeded`). The two half sets' classes are
matched one-to-one before any per-class FSC (:func:`matched_half_order`).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


def class_log_evidence(cross: np.ndarray, energy: np.ndarray, likelihood_scale: np.ndarray,
                       weights: np.ndarray, subsets: np.ndarray) -> np.ndarray:
    """``L_ik`` ``(N, K)``: the Gaussian log-likelihood ``beta (a_k X.Y - a_k^2 |Y|^2 / 2)`` of
    each particle under each class map at one amplitude ``a_k`` per class and half, the
    least-squares one over the half's particles weighted by ``weights`` ``(N, K)`` (their
    previous posteriors). From the whitened cross terms and prediction energies ``(N, K)``
    and each particle's likelihood scale ``(N,)``. One amplitude per class (not one per
    particle, which would score the shape alone): a class map made from fewer particles is
    noisier, and a per-particle amplitude would let the best-measured class win every
    particle on its lower noise alone; the Wiener-filtered map's shrunk amplitude is what
    the data predict."""
    cross, energy = np.asarray(cross, np.float64), np.asarray(energy, np.float64)
    out = np.zeros_like(cross)
    for h in np.unique(subsets):
        rows = subsets == h
        w = np.asarray(weights, np.float64)[rows]
        amplitude = np.sum(w * cross[rows], axis=0) / np.maximum(np.sum(w * energy[rows], axis=0), 1e-30)
        out[rows] = np.asarray(likelihood_scale)[rows, None] * (amplitude * cross[rows]
                                                                 - 0.5 * amplitude ** 2 * energy[rows])
    return out


def class_posteriors(log_evidence: np.ndarray, class_fractions: np.ndarray,
                     similarity: float = 0.0) -> np.ndarray:
    """Posteriors ``(N, K)`` over the classes: ``fraction_k exp((1 - similarity) L_ik)``
    normalised per particle, from the evidence ``(N, K)`` and the class fractions ``(K,)``
    (the prior; zeros allowed). ``similarity`` in [0, 1]: 1 ignores the evidence."""
    if not 0.0 <= similarity <= 1.0:
        raise ValueError(f"class similarity {similarity}: expected a value in [0, 1]")
    logp = (1.0 - similarity) * np.asarray(log_evidence, np.float64)
    with np.errstate(divide="ignore"):
        logp = logp + np.log(np.asarray(class_fractions, np.float64))[None, :]
    logp -= logp.max(axis=1, keepdims=True)
    p = np.exp(logp)
    return p / p.sum(axis=1, keepdims=True)


def similarity_at(iteration: int, start: float, iterations: int) -> float:
    """The class similarity of ``iteration`` (1-based): ``start`` at the first, falling
    linearly to 0 at iteration ``iterations + 1`` and after (``iterations`` 0: always 0)."""
    if iterations <= 0:
        return 0.0
    return float(start * max(0.0, 1.0 - (iteration - 1) / iterations))


def random_assignment(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """One class per particle, uniformly at random, as one-hot posteriors ``(n, k)``
    (RELION's first iteration from one reference copied ``k`` times)."""
    return np.eye(k)[rng.integers(0, k, n)]


def reseeded(posteriors: np.ndarray, min_fraction: float, rng: np.random.Generator,
             members: np.ndarray | None = None) -> tuple[np.ndarray, list[int]]:
    """The posteriors ``(N, K)`` with every class whose summed posterior is below
    ``min_fraction`` of ``N / K`` (among ``members`` ``(N,)`` bool, default all) given a
    random half of the largest class's particles (their posterior moved to it whole);
    and the classes re-seeded."""
    p = np.array(posteriors, np.float64)
    use = np.ones(len(p), bool) if members is None else np.asarray(members, bool)
    k = p.shape[1]
    done = []
    for c in range(k):
        sizes = p[use].sum(axis=0)
        if sizes[c] >= min_fraction * use.sum() / k:
            continue
        largest = int(np.argmax(sizes))
        pool = np.nonzero(use & (np.argmax(p, axis=1) == largest))[0]
        if len(pool) < 2:
            continue
        moved = rng.choice(pool, len(pool) // 2, replace=False)
        p[moved] = np.eye(k)[c]
        done.append(c)
    return p, done


def matched_half_order(half1: np.ndarray, half2: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """The order of half 2's classes that matches half 1's one-to-one ``(K,)``: half 2's
    class ``order[k]`` is half 1's class ``k`` (the assignment that maximises the summed
    correlation of the maps ``(K, D, D, D)`` inside ``mask``)."""
    k = len(half1)
    w = np.ones(half1.shape[1:]) if mask is None else mask

    def centred(maps: np.ndarray) -> np.ndarray:
        flat = (maps * w).reshape(k, -1).astype(np.float64)
        flat -= flat.mean(axis=1, keepdims=True)
        return flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-30)

    correlation = centred(half1) @ centred(half2).T
    rows, cols = linear_sum_assignment(-correlation)
    return cols[np.argsort(rows)]


def max_value_probability(posteriors: np.ndarray, top_weights: np.ndarray) -> np.ndarray:
    """RELION's ``rlnMaxValueProbDistribution`` ``(N,)``: the largest posterior over class x
    orientation x origin, from the class posteriors ``(N, K)`` and each class's best
    candidate's weight within the class ``(N, K)`` (1 with one candidate)."""
    return np.max(np.asarray(posteriors) * np.asarray(top_weights), axis=1)
