"""The E-step's scoring kernels in JAX, compiled by XLA for the CPU or, when JAX has one, a
GPU: the global search's GEMMs (:func:`best_origin_scores_jax`, as
:func:`cryoalign.align.scoring.best_origin_scores`) and the local passes' sampling and
scoring (:func:`local_scores_jax`, as :func:`cryoalign.align.scoring.score_per_particle` on
the references :func:`cryoalign.align.search.project_set` makes).

Shapes are padded to buckets before the call so that a refinement compiles a handful of
kernels, not one per chunk: particles to multiples of 32, reference blocks to multiples
of 256, coefficients to multiples of 64. Padded coefficients are zero on both sides and
padded rows are dropped, so they change nothing. The reduction over origins (best score
and its index) runs on the device; only ``(M, B)`` results come back.
"""

from __future__ import annotations

import weakref

import numpy as np

from cryoalign.align.scoring import FrequencySet, ParticleTerms, ReferenceBlock
from cryoalign.fourier.slicing import PaddedTransform

PARTICLE_BUCKET = 32
REFERENCE_BUCKET = 256
COEFFICIENT_BUCKET = 64


def padded_to(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` zero-padded at the end of each axis to ``shape`` (a kernel's shape bucket)."""
    out = np.zeros(shape, a.dtype)
    out[tuple(slice(0, n) for n in a.shape)] = a
    return out


def bucket_size(n: int, size: int) -> int:
    """``n`` rounded up to a multiple of ``size``."""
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
    pp = bucket_size(p, COEFFICIENT_BUCKET)
    mp, bp = bucket_size(m, REFERENCE_BUCKET), bucket_size(b, PARTICLE_BUCKET)
    stacked = padded_to(references.stacked.reshape(m, p, 2), (mp, pp, 2)).reshape(mp, 2 * pp)
    rows = padded_to(shifted.reshape(b * s, p, 2), (bp * s, pp, 2)).reshape(bp * s, 2 * pp)
    power = padded_to(references.power, (mp, pp))
    ctf2 = padded_to(terms.ctf2, (bp, pp))
    with_coverage = references.coverage is not None
    if references.coverage is not None:
        assert terms.energy is not None, "scoring with a coverage needs ParticleTerms.energy"
        coverage, energy = padded_to(references.coverage, (mp, pp)), padded_to(terms.energy, (bp, pp))
    else:
        coverage, energy = np.zeros((1, 1), np.float32), np.zeros((1, 1), np.float32)
    value, arg = _kernel(with_coverage)(stacked, power, rows, ctf2, coverage, energy, n_origins=s)
    return np.asarray(value)[:m, :b], np.asarray(arg)[:m, :b]


_DEVICE_ARRAYS: dict[int, tuple] = {}


def on_device(array: np.ndarray):
    """``array`` on JAX's default device, copied there once while it lives (a reference
    transform is used by every chunk of an E-step)."""
    import jax
    for key in [k for k, (ref, _) in _DEVICE_ARRAYS.items() if ref() is None]:
        del _DEVICE_ARRAYS[key]
    hit = _DEVICE_ARRAYS.get(id(array))
    if hit is None or hit[0]() is not array:
        hit = _DEVICE_ARRAYS[id(array)] = (weakref.ref(array), jax.device_put(array))
    return hit[1]


_LOCAL_KERNELS: dict[bool, object] = {}


def _local_kernel(with_coverage: bool):
    """The jitted local-pass kernel: sample each particle's own references and score them."""
    if with_coverage not in _LOCAL_KERNELS:
        import jax
        import jax.numpy as jnp

        from cryoalign.fourier.jax_slicing import sample_trilinear

        def scores(grid, coverage_grid, rotations, points, r2_max, data, phases, ctf2, energy):
            refs = sample_trilinear(grid, rotations, points, r2_max)                  # (B, K, P)
            shifted = data[:, None, :] * phases[None]                                  # (B, S, P)
            if with_coverage:
                seen = (sample_trilinear(coverage_grid, rotations, points, r2_max).real >= 0.5
                        ).astype(jnp.float32)
                refs = refs * seen
            cross = (jnp.einsum("bsp,bkp->bsk", shifted.real, refs.real)
                     + jnp.einsum("bsp,bkp->bsk", shifted.imag, refs.imag))
            norms = jnp.einsum("bp,bkp->bk", ctf2, refs.real ** 2 + refs.imag ** 2)
            scale = 1.0 / jnp.sqrt(jnp.maximum(norms, 1e-30))
            if with_coverage:
                region = jnp.einsum("bp,bkp->bk", energy, seen)
                scale = scale * jnp.sqrt(energy.sum(1)[:, None] / jnp.maximum(region, 1e-30))
            return cross * scale[:, None, :]

        _LOCAL_KERNELS[with_coverage] = jax.jit(scores)
    return _LOCAL_KERNELS[with_coverage]


def local_scores_jax(terms: ParticleTerms, phases: np.ndarray, transform: PaddedTransform,
                     rotations: np.ndarray, freqs: FrequencySet,
                     coverage: PaddedTransform | None = None) -> np.ndarray:
    """Scores ``(B, S, K)`` of each particle at its own rotations ``(B, K, 3, 3)`` and the
    shared origin ``phases`` ``(S, P)``: :func:`~cryoalign.align.scoring.score_per_particle`
    against the projections :func:`~cryoalign.align.search.project_set` (restricted to the
    ``coverage``, if given) would make, sampled on the device."""
    b, k = rotations.shape[:2]
    p = len(freqs.flat_index)
    bp, pp = bucket_size(b, PARTICLE_BUCKET), bucket_size(p, COEFFICIENT_BUCKET)
    scale = transform.pad * transform.box_size
    rot = padded_to(rotations.astype(np.float32), (bp, k, 3, 3))     # padded rows are dropped
    energy = terms.energy if terms.energy is not None else np.zeros_like(terms.ctf2)
    if coverage is not None:
        assert terms.energy is not None, "scoring with a coverage needs ParticleTerms.energy"
    out = _local_kernel(coverage is not None)(
        on_device(transform.data), on_device(coverage.data) if coverage is not None else None,
        rot, padded_to((freqs.points * scale).astype(np.float32), (pp, 3)), np.float32((0.5 * scale) ** 2),
        padded_to(terms.data.astype(np.complex64), (bp, pp)),
        padded_to(phases.astype(np.complex64), (len(phases), pp)),
        padded_to(terms.ctf2, (bp, pp)), padded_to(energy.astype(np.float32), (bp, pp)))
    return np.asarray(out)[:b]
