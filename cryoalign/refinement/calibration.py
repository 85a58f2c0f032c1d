"""The scale of the E-step's log-likelihood: how much of a score is noise.

The score ``s`` (:mod:`cryoalign.align.scoring`) is the whitened correlation normalised by
the prediction's norm. For a particle ``X = a T + noise`` the log-likelihood maximised over
the amplitude ``a`` is ``s^2 / (2 v)``, where ``v`` is the variance of the score of pure
noise. ``v`` would be 1 for white noise without a mask summed over the whole plane; the
half-plane sums, the soft mask that correlates neighbouring Fourier coefficients and the CTF
that spreads the prediction beyond the mask make it differ (about 0.6 for the benchmark's
64-px images in the box's inscribed disc, 0.77 in a 160 Å disc). The posterior weights of
the M-step and the posterior-mean poses use ``exp(beta s^2 / 2)`` with ``beta = 1 / v``,
measured here by scoring noise.
"""

from __future__ import annotations

import copy

import numpy as np

from cryoalign.align.coverage import sample_coverage
from cryoalign.align.scoring import FrequencySet, particle_terms, score_per_particle
from cryoalign.align.search import project_set
from cryoalign.fourier.frequencies import shell_index
from cryoalign.fourier.slicing import PaddedTransform
from cryoalign.fourier.transforms import irfft_centered, rfft_centered
from cryoalign.refinement.particle_data import noise_groups


def noise_like_particles(box_size: int, ndim: int, mask: np.ndarray, inv_sigma2: np.ndarray,
                         n: int, rng: np.random.Generator, groups: np.ndarray | None = None) -> np.ndarray:
    """``n`` real-space noise boxes ``(n, D[, D], D)`` whose power per shell, once multiplied
    by ``mask``, is ``1 / inv_sigma2`` (the noise model the scores are whitened with): one
    spectrum ``(S,)`` for all, or one per noise group ``(G, S)`` with box ``i`` drawn from
    row ``groups[i]`` (without ``groups``: the groups' mean noise power, as
    :func:`~cryoalign.align.scoring.particle_whitening`)."""
    shape = (box_size,) * ndim
    inv = np.asarray(inv_sigma2)
    if inv.ndim == 2:
        inv = inv[np.asarray(groups)] if groups is not None else 1.0 / np.mean(1.0 / inv, axis=0)
    shells = np.minimum(shell_index(shape), inv.shape[-1] - 1)
    # masking noise of power S per coefficient leaves S * sum(mask^2) / D^ndim, and
    # unit-variance white pixels have power D^ndim: filter white noise by the square root
    gain = 1.0 / np.sqrt(inv[..., shells] * float(np.sum(np.asarray(mask, np.float64) ** 2)))
    white = rng.standard_normal((n,) + shape).astype(np.float32)
    return irfft_centered(rfft_centered(white, ndim) * gain, shape).astype(np.float32)


def prepared_noise(model, indices: np.ndarray, inv_sigma2: np.ndarray, rng: np.random.Generator,
                   max_frequency: float = 1.0):
    """Noise boxes (:func:`noise_like_particles`) in place of the particles ``indices``,
    through the model's own preparation (its mask, the particles' CTFs or wedges, out to
    ``max_frequency``) and, with one noise model per group, each drawn from its particle's
    group's; a CTF-premultiplied particle's box coloured by ``|c|`` (its noise is ``c``
    times the detector's). Returns the prepared chunk (its ``spectra`` the noise's)."""
    from dataclasses import replace
    d, ndim = model.particles.box_size, model.ndim
    groups = noise_groups(model.particles)[indices] if np.ndim(inv_sigma2) == 2 else None
    boxes = noise_like_particles(d, ndim, model.mask, inv_sigma2, len(indices), rng, groups)
    noisy = copy.copy(model)
    noisy.load = lambda idx: boxes                 # prepare() loads the chunk once
    data = noisy.prepare(indices, max_frequency)
    power = getattr(data, "noise_power", None)
    return data if power is None else replace(data, spectra=data.spectra * np.sqrt(power))


def likelihood_scale(model, transform: PaddedTransform, freqs: FrequencySet, inv_sigma2: np.ndarray,
                     rotations: np.ndarray, indices: np.ndarray, rng: np.random.Generator,
                     coverage: PaddedTransform | None = None, chunk_size: int = 64) -> float:
    """``beta = 1 / Var(s)`` for scores of pure noise against the reference ``transform``.

    The noise boxes (:func:`noise_like_particles`) go through the model's own preparation
    (its mask, and the data weights of the particles ``indices``: CTFs, wedges) and are
    scored at the frequencies ``freqs`` against the reference at ``rotations`` ``(n, 3, 3)``
    (one per noise box, e.g. the particles' current poses), with the reference's
    ``coverage`` if it has one. With one noise model per group ``(G, S)`` each box is drawn
    from, and whitened by, its particle's group's
    (:func:`~cryoalign.refinement.particle_data.noise_groups`); a CTF-premultiplied
    particle's box is coloured by ``|c|`` (its noise is ``c`` times the detector's).
    """
    scores = []
    zero = np.ones((1, len(freqs.flat_index)), np.complex64)           # the origin as it is
    groups = noise_groups(model.particles) if np.ndim(inv_sigma2) == 2 else None
    for start in range(0, len(indices), chunk_size):
        chunk = indices[start:start + chunk_size]
        own = None if groups is None else groups[chunk]
        data = prepared_noise(model, chunk, inv_sigma2, rng, freqs.reach)   # CTFs only where scored
        terms = particle_terms(data.spectra, data.weights, inv_sigma2, freqs, data.norm_weights, own)
        rot = rotations[start:start + chunk_size]
        refs = project_set(transform, rot, freqs)[:, None]
        seen = None if coverage is None else sample_coverage(coverage, rot, freqs.points)[:, None]
        scores.append(score_per_particle(terms, zero, refs, seen).ravel())
    variance = float(np.var(np.concatenate(scores)))
    return 1.0 / max(variance, 1e-6)
