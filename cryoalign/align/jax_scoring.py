"""The global-search scoring kernel in JAX: the same GEMMs as
:func:`cryoalign.align.scoring.best_origin_scores`, compiled by XLA for the CPU or, when
JAX has one, a GPU.

Shapes are padded to buckets before the call so that a refinement compiles a handful of
kernels, not one per chunk: particles to multiples of 32, reference blocks to multiples
of 256, coefficients to multiples of 64. Padded coefficients are zero on both sides and
padded rows are dropped, so they change nothing. The reduction over origins (best score
and its index) runs on the device; only ``(M, B)`` results come back.
"""

from __future__ import annotations

import numpy as np

from cryoalign.align.scoring import ParticleTerms, ReferenceBlock

PARTICLE_BUCKET = 32
REFERENCE_BUCKET = 256
COEFFICIENT_BUCKET = 64


def _padded(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    out = np.zeros(shape, a.dtype)
    out[tuple(slice(0, n) for n in a.shape)] = a
    return out


def _bucket(n: int, size: int) -> int:
    return -(-n // size) * size


_KERNELS: dict[bool, object] = {}


def _kernel(with_coverage: bool):
    """The jitted kernel (built on first use, so importing this module needs no JAX)."""
    if with_coverage not in _KERNELS:
        import jax
        import jax.numpy as jnp

        def best(stacked, power, shifted, ctf2, coverage, energy, n_origins: int):
            cross = stacked @ shifted.T                                   # (M, B*S)
            norms = power @ ctf2.T                                        # (M, B)
            scores = cross.reshape(cross.shape[0], ctf2.shape[0], n_origins)
            scale = 1.0 / jnp.sqrt(jnp.maximum(norms, 1e-30))
            if with_coverage:
                seen = coverage @ energy.T
                scale = scale * jnp.sqrt(energy.sum(1)[None] / jnp.maximum(seen, 1e-30))
            scores = scores * scale[:, :, None]
            return scores.max(axis=2), scores.argmax(axis=2)

        _KERNELS[with_coverage] = jax.jit(best, static_argnames="n_origins")
    return _KERNELS[with_coverage]


def best_origin_scores_jax(terms: ParticleTerms, shifted: np.ndarray, references: ReferenceBlock
                           ) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`cryoalign.align.scoring.best_origin_scores`: the best score over the
    origins for every (reference, particle), ``(M, B)``, and its origin index."""
    m, b = len(references), len(terms.data)
    s = len(shifted) // b
    p = terms.ctf2.shape[1]
    pp = _bucket(p, COEFFICIENT_BUCKET)
    mp, bp = _bucket(m, REFERENCE_BUCKET), _bucket(b, PARTICLE_BUCKET)
    stacked = _padded(references.stacked.reshape(m, p, 2), (mp, pp, 2)).reshape(mp, 2 * pp)
    rows = _padded(shifted.reshape(b * s, p, 2), (bp * s, pp, 2)).reshape(bp * s, 2 * pp)
    power = _padded(references.power, (mp, pp))
    ctf2 = _padded(terms.ctf2, (bp, pp))
    with_coverage = references.coverage is not None
    if references.coverage is not None:
        assert terms.energy is not None, "scoring with a coverage needs ParticleTerms.energy"
        coverage, energy = _padded(references.coverage, (mp, pp)), _padded(terms.energy, (bp, pp))
    else:
        coverage, energy = np.zeros((1, 1), np.float32), np.zeros((1, 1), np.float32)
    value, arg = _kernel(with_coverage)(stacked, power, rows, ctf2, coverage, energy, n_origins=s)
    return np.asarray(value)[:m, :b], np.asarray(arg)[:m, :b]
