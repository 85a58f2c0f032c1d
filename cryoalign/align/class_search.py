"""Scores of particles against K classes over in-plane rotations and origins: the class
evidence on a coarse grid and the local refinement of each class's best cell.

The score is the Gaussian log-likelihood of the image under the class's prediction ``c Y``
(RELION's E-step), over the half-plane coefficients of
:class:`~cryoalign.align.scoring.FrequencySet`, whitened by the noise power ``sigma^2``::

    ll[k, psi, o] = 2 Re sum c X e^{-2 pi i k.o} conj(Y_k,psi) / sigma^2
                    - sum c^2 |Y_k,psi|^2 / sigma^2  + log pi_k + log prior(o)

With :class:`~cryoalign.align.scoring.ParticleTerms` ``data = c X / sigma^2`` and
``ctf2 = c^2 / sigma^2`` the two sums are the GEMMs of
:func:`~cryoalign.align.scoring.score_against_set` before its division: ``cross`` and
``norms``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np


@dataclass(frozen=True)
class ClassEvidence:
    """Per particle and class, over the class's coarse cells (rotation x origin):
    ``log_evidence`` ``(B, K)`` ``log sum exp ll`` and ``best_cell`` ``(B, K)`` the index
    ``r * S + s`` of the largest ``ll``; ``top`` ``(B,)`` the largest ``ll`` of all cells."""

    log_evidence: np.ndarray
    best_cell: np.ndarray
    top: np.ndarray


#: Cells more than this below their class's best add less than e^-30 each: not summed.
NEGLIGIBLE = 30.0


@numba.njit(parallel=True, fastmath=True, cache=True)
def _evidence(cross, norms, n_classes, log_prior_class, log_prior_offset, evidence, best, top):
    m, bs = cross.shape
    b_count, s_count = log_prior_offset.shape
    r_count = m // n_classes
    for b in numba.prange(b_count):
        overall = -np.inf
        values = np.empty(s_count, np.float32)
        for k in range(n_classes):
            peak, arg = -np.inf, 0
            for r in range(r_count):                       # pass 1: the class's best cell
                row = k * r_count + r
                base = log_prior_class[k] - norms[row, b]
                for s in range(s_count):
                    v = 2.0 * cross[row, b * s_count + s] + base + log_prior_offset[b, s]
                    if v > peak:
                        peak, arg = v, r * s_count + s
            total = 0.0
            for r in range(r_count):                       # pass 2: sum exp(ll - peak)
                row = k * r_count + r
                base = log_prior_class[k] - norms[row, b] - peak
                for s in range(s_count):
                    values[s] = 2.0 * cross[row, b * s_count + s] + base + log_prior_offset[b, s]
                for s in range(s_count):
                    if values[s] > -NEGLIGIBLE:
                        total += np.exp(values[s])
            evidence[b, k] = peak + np.log(total)
            best[b, k] = arg
            overall = max(overall, peak)
        top[b] = overall


def class_evidence(cross: np.ndarray, norms: np.ndarray, n_classes: int,
                   log_prior_class: np.ndarray, log_prior_offset: np.ndarray) -> ClassEvidence:
    """:class:`ClassEvidence` of ``B`` particles from the GEMM terms ``cross``
    ``(K R, B S)`` (row ``k R + r``: class ``k`` at rotation ``r``; column ``b S + s``:
    particle ``b`` at trial origin ``s``) and ``norms`` ``(K R, B)``, with the classes' log
    priors ``(K,)`` and the trial origins' ``(B, S)``."""
    b = log_prior_offset.shape[0]
    evidence = np.empty((b, n_classes))
    best = np.empty((b, n_classes), np.int64)
    top = np.empty(b)
    _evidence(np.ascontiguousarray(cross, np.float32), np.ascontiguousarray(norms, np.float32),
              n_classes, np.asarray(log_prior_class, np.float64),
              np.ascontiguousarray(log_prior_offset, np.float64), evidence, best, top)
    return ClassEvidence(evidence, best, top)


@dataclass(frozen=True)
class RefinedCells:
    """The best fine sample near each candidate cell: ``log_likelihood`` ``(J,)`` (with the
    priors), ``rotation`` ``(J,)`` index on the fine rotation grid, ``offset_px`` ``(J, 2)``
    ``(x, y)`` relative to the particle's search centre."""

    log_likelihood: np.ndarray
    rotation: np.ndarray
    offset_px: np.ndarray


@numba.njit(parallel=True, fastmath=True, cache=True)
def _refine(data, ctf2, qx, qy, refs, particle, cls, rotation, offset, step, log_prior_class,
            centre_from_prior, inv_two_sigma2, out_ll, out_r, out_o):
    n_rot = refs.shape[1]
    p_count = data.shape[1]
    for j in numba.prange(len(particle)):
        b, k = particle[j], cls[j]
        phase = np.empty(p_count, np.complex64)
        ux = np.empty(p_count, np.complex64)
        uy = np.empty(p_count, np.complex64)
        for p in range(p_count):
            t = -2.0 * np.pi * (qx[p] * offset[j, 0] + qy[p] * offset[j, 1])
            phase[p] = complex(np.cos(t), np.sin(t)) * data[b, p]
            tx, ty = -2.0 * np.pi * qx[p] * step, -2.0 * np.pi * qy[p] * step
            ux[p] = complex(np.cos(tx), np.sin(tx))
            uy[p] = complex(np.cos(ty), np.sin(ty))
        best = -np.inf
        for dr in range(-1, 2):
            r = (rotation[j] + dr) % n_rot
            norm = 0.0
            for p in range(p_count):
                y = refs[k, r, p]
                norm += ctf2[b, p] * (y.real * y.real + y.imag * y.imag)
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    ox, oy = offset[j, 0] + dx * step, offset[j, 1] + dy * step
                    ex = centre_from_prior[b, 0] + ox
                    ey = centre_from_prior[b, 1] + oy
                    cross = 0.0
                    for p in range(p_count):
                        f = phase[p]
                        f = f * ux[p] if dx == 1 else (f * np.conj(ux[p]) if dx == -1 else f)
                        f = f * uy[p] if dy == 1 else (f * np.conj(uy[p]) if dy == -1 else f)
                        y = refs[k, r, p]
                        cross += f.real * y.real + f.imag * y.imag
                    v = (2.0 * cross - norm + log_prior_class[k]
                         - (ex * ex + ey * ey) * inv_two_sigma2)
                    if v > best:
                        best = v
                        out_r[j] = r
                        out_o[j, 0], out_o[j, 1] = ox, oy
        out_ll[j] = best


def refine_cells(data: np.ndarray, ctf2: np.ndarray, points: np.ndarray, references: np.ndarray,
                 particle: np.ndarray, cls: np.ndarray, rotation: np.ndarray, offset_px: np.ndarray,
                 step_px: float, log_prior_class: np.ndarray, centre_from_prior_px: np.ndarray,
                 offset_sigma_px: float) -> RefinedCells:
    """Refine ``J`` candidate cells, each (particle ``particle[j]``, class ``cls[j]``, fine
    rotation index ``rotation[j]``, relative origin ``offset_px[j]``), over the 3 x 3 x 3
    neighbours: rotations ``r - 1, r, r + 1`` of the fine grid of ``references``
    ``(K, R, P)`` and origins ``o + (dx, dy) step_px`` (``dx, dy`` in -1, 0, 1).

    ``data``, ``ctf2`` ``(B, P)``: the particles' terms (re-centred at their search centres),
    ``points`` ``(P, 2+)`` the frequencies (cycles per pixel). The origin prior is a
    Gaussian of ``offset_sigma_px`` about the origin the particle came with
    (``centre_from_prior_px`` ``(B, 2)``: its search centre minus that origin)."""
    j = len(particle)
    out_ll, out_r, out_o = np.empty(j), np.empty(j, np.int64), np.empty((j, 2))
    pts = np.asarray(points, np.float64)
    _refine(np.ascontiguousarray(data, np.complex64), np.ascontiguousarray(ctf2, np.float32),
            pts[:, 0].copy(), pts[:, 1].copy(), np.ascontiguousarray(references, np.complex64),
            np.asarray(particle, np.int64), np.asarray(cls, np.int64), np.asarray(rotation, np.int64),
            np.ascontiguousarray(offset_px, np.float64), float(step_px),
            np.asarray(log_prior_class, np.float64), np.ascontiguousarray(centre_from_prior_px, np.float64),
            0.5 / offset_sigma_px ** 2, out_ll, out_r, out_o)
    return RefinedCells(out_ll, out_r, out_o)
