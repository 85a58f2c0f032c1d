"""The E-step score: noise-whitened, CTF-weighted normalised cross-correlation in Fourier space.

For particle ``n`` (spectrum ``X``, CTF ``c``), trial origin ``o_s`` and reference
projection ``Y_m``, with per-shell noise power ``sigma^2(k)``::

    score[n, s, m] = Re sum_k c X e^{-2 pi i k.o_s} conj(Y_m) / sigma^2
                     / sqrt( sum_k c^2 |Y_m|^2 / sigma^2 )

the maximum-likelihood choice of pose under white-per-shell Gaussian noise when the
reference amplitude scale is unknown: the numerator is the data term of the Gaussian
log-likelihood and dividing by the predicted image's norm makes the score invariant to the
reference's scale (an initial map from another program need not match the particles'
units). Both sums are shift-invariant, so every (particle x shift) row and every
orientation column meet in one real GEMM over stacked ``(Re, Im)`` coefficients, plus a
second, ``1/S`` smaller GEMM for the norms (``cryoalign`` ALGORITHMS §2.1).

Only the half-plane coefficients with ``0 < |k| D <= r`` are used, each of which stands
for itself and its Hermitian mirror (the DC term is dropped: mean subtraction).

When the reference itself is measured only on part of Fourier space (a subtomogram
average: coverage ``C_m``, the reference's measured region rotated to orientation ``m``),
the sums run over ``Omega = W_n ∩ C_m`` only and the particle side is normalised over
``Omega`` too (the constrained correlation of Förster et al. 2008)::

    score[n, s, m] = Re sum_Omega (...) / sqrt( sum_Omega c^2 |Y_m|^2 / sigma^2 )
                     * sqrt( E_n / sum_Omega |c X|^2 / sigma^2 )

``E_n`` (the particle's whitened energy over all of its measured coefficients) keeps the
scale of the score without coverage, to which this reduces when ``C_m = 1``. The
particle's energy over ``Omega`` is a third GEMM, ``(M, P) @ (P, B)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from cryoalign.align.batched_gemm import stacked_matmul
from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.fourier.phasors import phasors


@dataclass(frozen=True)
class FrequencySet:
    """The Fourier coefficients scored: ``P`` half-plane points within a radius.

    ``flat_index`` indexes the flattened ``(D, D//2+1)`` rfft grid; ``points`` are their
    ``(kx, ky, 0)`` in cycles per pixel; ``shell`` their integer shell.
    """

    flat_index: np.ndarray
    points: np.ndarray
    shell: np.ndarray
    box_size: int
    radius_shells: float

    @property
    def reach(self) -> float:
        """A frequency (cycles per pixel) beyond every point, by one shell: how far data
        weights (CTFs) must be known to score these points, free of rounding at the edge."""
        return (self.radius_shells + 1.0) / self.box_size


def frequency_set(box_size: int, radius_shells: float, ndim: int = 2) -> FrequencySet:
    """Half-space rfft coefficients of a ``D^ndim`` box with ``0 < |k| D <= radius_shells``,
    without Hermitian duplicates (on the ``k_x = 0`` plane only the half with the first
    non-zero of ``k_y`` (, ``k_z``) positive is kept) and without Nyquist planes.
    ``points`` are ``(kx, ky, kz)`` (``kz = 0`` for images: the central section)."""
    grids = rfft_frequencies((box_size,) * ndim)[::-1]           # (kx, ky[, kz])
    kx = grids[0]
    r = np.sqrt(sum(g ** 2 for g in grids)) * box_size
    mirror_free = kx > 0
    rest = np.ones(kx.shape, dtype=bool)
    for g in grids[1:]:                                           # kx = 0: first non-zero of ky, kz > 0
        mirror_free |= (kx == 0) & rest & (g > 0)
        rest &= g == 0
    keep = (r > 0) & (r <= radius_shells) & mirror_free & np.all([np.abs(g) < 0.5 for g in grids], axis=0)
    flat = np.flatnonzero(keep)
    pts = np.zeros((flat.size, 3))
    for axis, g in enumerate(grids):
        pts[:, axis] = g.ravel()[flat]
    return FrequencySet(flat, pts, np.rint(r.ravel()[flat]).astype(np.int64), box_size,
                        float(radius_shells))


def shift_phases(freqs: FrequencySet, origins_px: np.ndarray) -> np.ndarray:
    """``(S, P)`` complex64 factors ``exp(-2 pi i k . o_s)`` that re-centre a particle whose
    RELION origin is ``o_s`` (pixels, ``(S, 2)`` as ``(x, y)`` or ``(S, 3)`` with ``z``)."""
    o = np.asarray(origins_px, dtype=np.float64)
    return phasors(o @ freqs.points[:, :o.shape[1]].T)


def stack_real(z: np.ndarray) -> np.ndarray:
    """``[..., 2P]`` float32 real view of complex ``[..., P]`` (``Re, Im`` interleaved, no
    copy for contiguous complex64): ``stack_real(a) . stack_real(b) = Re(a . conj(b))``."""
    return np.ascontiguousarray(z, dtype=np.complex64).view(np.float32)


@dataclass(frozen=True)
class ParticleTerms:
    """Per-particle factors of the score for a chunk of ``B`` particles.

    ``data`` ``(B, P)`` complex64 = ``c X / sigma^2``; ``ctf2`` ``(B, P)`` float32 =
    ``c^2 / sigma^2``; ``energy`` ``(B, P)`` float32 = ``|c X|^2 / sigma^2``, needed only
    to score against references with a coverage.
    """

    data: np.ndarray
    ctf2: np.ndarray
    energy: np.ndarray | None = None

    def repeat(self, k: int) -> "ParticleTerms":
        """Each particle's terms ``k`` times in a row (for ``k`` candidates each)."""
        return ParticleTerms(np.repeat(self.data, k, 0), np.repeat(self.ctf2, k, 0),
                             None if self.energy is None else np.repeat(self.energy, k, 0))

    def take(self, index: slice | np.ndarray) -> "ParticleTerms":
        """The terms of the particles ``index`` (a slice or indices)."""
        return ParticleTerms(self.data[index], self.ctf2[index],
                             None if self.energy is None else self.energy[index])

    def recentred(self, phases: np.ndarray) -> "ParticleTerms":
        """The terms of the particles multiplied by per-particle phases ``(B, P)``."""
        return ParticleTerms(self.data * phases, self.ctf2, self.energy)


def particle_whitening(inv_sigma2: np.ndarray, shell: np.ndarray, n_particles: int,
                       groups: np.ndarray | None = None) -> np.ndarray:
    """``1/sigma^2`` at the points of integer shells ``shell`` ``(P,)``: ``(1, P)`` float32
    for one spectrum shared by all particles, ``(B, P)`` for one spectrum per particle.

    ``inv_sigma2`` ``(S,)`` (or ``(1, S)``): one spectrum for all; ``(G, S)`` with ``groups``
    ``(B,)``: particle ``b`` takes row ``groups[b]`` (one noise model per optics group); a
    spectrum per particle ``(B, S)`` is ``groups = arange(B)``. ``(G > 1, S)`` without
    ``groups`` (a caller that does not know the particles' groups): the groups' mean noise
    power, ``1 / mean_g sigma^2_g``, for all."""
    inv = np.asarray(inv_sigma2)
    if inv.ndim == 1:
        return inv[shell][None].astype(np.float32)
    if groups is not None:
        inv = inv[np.asarray(groups)]
        if len(inv) != n_particles:
            raise ValueError(f"{len(inv)} noise groups given for {n_particles} particles")
    elif len(inv) > 1:
        inv = 1.0 / np.mean(1.0 / inv, axis=0, keepdims=True)
    return inv[:, shell].astype(np.float32)


def particle_terms(spectra: np.ndarray, ctf: np.ndarray | None, inv_sigma2: np.ndarray,
                   freqs: FrequencySet, norm_weights: np.ndarray | None = None,
                   groups: np.ndarray | None = None) -> ParticleTerms:
    """Score factors from rfft spectra ``(B, *grid)``, data weights on the same grid (CTF,
    wedge or 3D CTF; None: 1) and ``1/sigma^2`` per shell (indexed by shell number): one
    spectrum ``(S,)`` for all particles, or one per noise group ``(G, S)`` with each
    particle's group ``groups`` ``(B,)`` (:func:`particle_whitening`; a prepared chunk's
    ``noise_group``). One group gives the same numbers as its one spectrum.

    The norm term uses the squared data weights (the predicted particle's energy over
    the measured region: wedge-aware for subtomograms) unless ``norm_weights`` are given
    (e.g. ones, for a plain, unconstrained cross-correlation)."""
    b = len(spectra)
    x = spectra.reshape(b, -1)[:, freqs.flat_index]
    w = particle_whitening(inv_sigma2, freqs.shell, b, groups)
    c = np.ones((1, x.shape[1]), np.float32) if ctf is None else ctf.reshape(b, -1)[:, freqs.flat_index]
    c2 = c * c if norm_weights is None else norm_weights.reshape(len(norm_weights), -1)[:, freqs.flat_index]
    data = (c * x * w).astype(np.complex64)
    return ParticleTerms(data, np.broadcast_to(c2 * w, x.shape).astype(np.float32),
                         (np.abs(data) ** 2 / w).astype(np.float32))


@dataclass(frozen=True)
class ReferenceBlock:
    """Shared reference projections in GEMM form: ``stacked`` ``(M, 2P)`` float32
    ``[Re | Im]``, ``power`` ``(M, P)`` float32 ``|Y|^2`` (built once per iteration) and,
    for a reference measured on part of Fourier space, its rotated ``coverage`` ``(M, P)``
    0/1 (the projections are already zero outside it)."""

    stacked: np.ndarray
    power: np.ndarray
    coverage: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.stacked)

    def slice(self, sl: slice) -> "ReferenceBlock":
        return ReferenceBlock(self.stacked[sl], self.power[sl],
                              None if self.coverage is None else self.coverage[sl])


def reference_block(projections: np.ndarray, coverage: np.ndarray | None = None) -> ReferenceBlock:
    """GEMM-ready form of ``(M, P)`` complex reference projections, restricted to their
    ``coverage`` ``(M, P)`` if given."""
    if coverage is not None:
        projections = projections * coverage
    return ReferenceBlock(stack_real(projections), (np.abs(projections) ** 2).astype(np.float32),
                          coverage)


def _over_region(scores: np.ndarray, total: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Rescale scores by ``sqrt(total / seen)``: the particle normalised over the region
    scored (``seen``, broadcastable to the scores without their origin axis) rather than
    over all its coefficients (``total``)."""
    return scores * np.sqrt(total / np.maximum(seen, 1e-30))[..., None]


def shifted_particles(terms: ParticleTerms, phases: np.ndarray) -> np.ndarray:
    """``(B * S, 2P)`` float32 rows of every particle re-centred at every trial origin."""
    b, p = terms.data.shape
    return stack_real((terms.data[:, None, :] * phases[None]).reshape(b * len(phases), p))


def score_against_set(terms: ParticleTerms, shifted: np.ndarray, references: ReferenceBlock
                      ) -> np.ndarray:
    """Scores of ``B`` particles x ``S`` origins (``shifted`` from
    :func:`shifted_particles`) against ``M`` shared references: two GEMMs. The result is
    orientation-major, ``(M, B, S)``, so reductions over origins run on contiguous memory."""
    b = len(terms.data)
    cross = references.stacked @ shifted.T                             # (M, B*S)
    norms = references.power @ terms.ctf2.T                            # (M, B)
    scores = cross.reshape(len(references), b, -1) / np.sqrt(np.maximum(norms, 1e-30))[:, :, None]
    if references.coverage is None:
        return scores
    assert terms.energy is not None, "scoring with a coverage needs ParticleTerms.energy"
    return _over_region(scores, terms.energy.sum(1)[None], references.coverage @ terms.energy.T)


def best_origin_scores(terms: ParticleTerms, shifted: np.ndarray, references: ReferenceBlock
                       ) -> tuple[np.ndarray, np.ndarray]:
    """For every (reference, particle), the best score over the ``S`` origins and its
    origin index: ``(M, B)`` float32 and ``(M, B)`` int (numpy/BLAS kernel).

    The normalisation is positive and the same for all origins of a (reference,
    particle) pair, so the best origin is found on the raw cross terms (one pass in
    numba, no ``(M, B, S)`` division) and only the ``(M, B)`` winners are scaled."""
    b = len(terms.data)
    cross = references.stacked @ shifted.T                              # (M, B*S)
    norms = references.power @ terms.ctf2.T                             # (M, B)
    scale = 1.0 / np.sqrt(np.maximum(norms, 1e-30))
    if references.coverage is not None:
        assert terms.energy is not None, "scoring with a coverage needs ParticleTerms.energy"
        seen = references.coverage @ terms.energy.T
        scale = scale * np.sqrt(terms.energy.sum(1)[None] / np.maximum(seen, 1e-30))
    return _max_over_last(cross.reshape(len(references), b, -1), scale.astype(np.float32))


@numba.njit(parallel=True, cache=True)
def _max_over_last(values, scale):
    """``(max over the last axis x scale, its first index)`` of ``(M, B, S)`` values."""
    m, b, s = values.shape
    best = np.empty((m, b), np.float32)
    arg = np.empty((m, b), np.int64)
    for i in numba.prange(m):
        for j in range(b):
            top, k = values[i, j, 0], 0
            for q in range(1, s):
                if values[i, j, q] > top:
                    top, k = values[i, j, q], q
            best[i, j] = top * scale[i, j]
            arg[i, j] = k
    return best, arg


@numba.njit(parallel=True, fastmath=True, cache=True)
def _weighted_power(references, weights):
    """``sum_p weights[b, p] |references[b, k, p]|^2``, ``(B, K)`` float32, in one pass
    over ``(B, K, P)`` complex references (no ``|Y|^2`` temporary)."""
    b, k, p = references.shape
    out = np.empty((b, k), np.float32)
    for i in numba.prange(b):
        for j in range(k):
            acc = 0.0
            for q in range(p):
                v = references[i, j, q]
                acc += weights[i, q] * (v.real * v.real + v.imag * v.imag)
            out[i, j] = acc
    return out


def score_per_particle(terms: ParticleTerms, phases: np.ndarray, references: np.ndarray,
                       coverage: np.ndarray | None = None) -> np.ndarray:
    """Scores ``(B, S, K)`` against each particle's own ``K`` projections ``(B, K, P)``
    (restricted to their ``coverage`` ``(B, K, P)`` if given); ``phases`` may be shared
    ``(S, P)`` or per particle ``(B, S, P)``."""
    if coverage is not None:
        references = references * coverage
    if phases.ndim == 2:
        phases = np.broadcast_to(phases[None], (len(terms.data),) + phases.shape)
    shifted = stack_real(terms.data[:, None, :] * phases)              # (B, S, 2P)
    cross = stacked_matmul(shifted, np.swapaxes(stack_real(references), 1, 2))  # (B, S, K)
    norms = _weighted_power(references, terms.ctf2)                    # (B, K)
    scores = cross / np.sqrt(np.maximum(norms, 1e-30))[:, None, :]
    if coverage is None:
        return scores
    assert terms.energy is not None, "scoring with a coverage needs ParticleTerms.energy"
    seen = np.einsum("bp,bkp->bk", terms.energy, coverage)
    return np.swapaxes(_over_region(np.swapaxes(scores, 1, 2), terms.energy.sum(1)[:, None], seen), 1, 2)

