"""Class posteriors of a K-class refinement (3D classification), as pure functions on arrays.

Each particle ``i`` is searched against every class ``k``; its class evidence ``L_ik`` is
the log-sum-exp of the log-likelihoods of the candidates kept in that class (the best pose
and, with marginal poses, the others around it: :func:`class_log_evidence`). The class
posteriors (RELION's ``pdf_class`` prior times the evidence, ``convertAllSquaredDifferences
ToWeights``) are tempered early in the run by a *class similarity* ``s`` (cryoSPARC's): the
evidence differences count ``(1 - s)`` times, with ``s`` annealed to 0, so that the first,
still noisy, maps cannot pull every particle into one class (:func:`class_posteriors`,
:func:`similarity_at`). A class that falls below a share of the particles is re-seeded
from a random half of the largest (:func:`reseeded`). The two half sets' classes are
matched one-to-one before any per-class FSC (:func:`matched_half_order`).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from cryoalign.align.search import log_likelihood


def class_log_evidence(scores: np.ndarray, top_weight: np.ndarray | None,
                       likelihood_scale: float) -> np.ndarray:
    """``L_i`` ``(N,)`` of one class: the log-sum-exp over a particle's kept candidates of
    ``beta s^2/2``, from its best score ``scores`` ``(N,)`` and the normalised weight of that
    best candidate ``top_weight`` ``(N,)`` (``None``: one candidate), as
    ``ll(best) - log w_best``."""
    ll = log_likelihood(np.asarray(scores, np.float64), likelihood_scale)
    if top_weight is None:
        return ll
    return ll - np.log(np.clip(top_weight, 1e-300, 1.0))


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
