"""One noise model per optics group, sampled over the whole stack (issue 33 §5).

Two sessions of the same particle at different noise levels, merged into one stack with
two optics groups and sorted by group, so that the first 1,000 rows are all the first
session (a RELION STAR sorted by micrograph): each group's whitening must be that group's
own noise, which the simulation knows (white noise of std sigma, times the image window).
"""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.align.scoring import frequency_set, particle_terms
from cryoalign.fourier.filters import fourier_crop, soft_sphere_mask
from cryoalign.fourier.slicing import prepare_transform
from cryoalign.fourier.transforms import irfft_centered, rfft_centered
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.optics.ctf import ctf_2d
from cryoalign.refinement.calibration import likelihood_scale
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.noise_model import (
    group_mean_power_whitening,
    mean_power_whitening,
    residual_noise,
    residual_whitening,
    spread_sample,
)
from cryoalign.refinement.particle_data import SingleParticleData, noise_groups
from cryoalign.refinement.state import RefineState
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set, simulate_images

DIAMETER = 170.0
SESSIONS = ((1200, 0.1), (600, 0.02))       # (particles, SNR): the first 1,000 rows are session 1


@pytest.fixture(scope="module")
def two_sessions(cftr_map):
    """1,800 CFTR images at 32 px (6 Å/px) with CTFs: 1,200 at SNR 0.1 (optics group 1)
    followed by 600 at SNR 0.02 (group 2); the noise sigma of each session."""
    volume, pixel = cftr_map
    small = fourier_crop(volume, 32)
    rng = np.random.default_rng(11)
    n = sum(k for k, _ in SESSIONS)
    particles = random_particle_set(SPAConfig(n_particles=n, max_shift_px=1.5), 32, 2 * pixel, rng)
    images, sigmas, start = [], [], 0
    for k, snr in SESSIONS:
        part, sigma = simulate_images(small, particles.take(slice(start, start + k)), snr, rng)
        images.append(part)
        sigmas.append(sigma)
        start += k
    groups = np.repeat([1, 2], [k for k, _ in SESSIONS])
    particles = particles.replace(optics_group=groups)
    stack = np.concatenate(images)
    model = SingleParticleData(particles, lambda idx: stack[idx], DIAMETER)
    return small, particles, model, np.array(sigmas), stack


def noise_power(model, sigma) -> np.ndarray:
    """White noise of std ``sigma`` times the soft disc, unnormalised 2D DFT: every
    coefficient's mean power is ``sigma^2 sum_pixels mask^2`` (an independent figure: the
    simulation's sigma and the window)."""
    d, pixel = model.particles.box_size, model.particles.pixel_size_angstrom
    disc = soft_sphere_mask(d, 0.5 * DIAMETER / pixel, 3.0, ndim=2)
    return np.asarray(sigma) ** 2 * float(np.sum(disc.astype(np.float64) ** 2))


def test_the_sessions_differ_and_the_first_rows_are_one_session(two_sessions):
    _, particles, _, sigmas, _ = two_sessions
    assert sigmas[1] ** 2 > 4 * sigmas[0] ** 2                  # SNR 0.02 vs 0.1: 5x the noise power
    assert np.all(particles.optics_group[:1000] == 1)
    np.testing.assert_array_equal(noise_groups(particles), particles.optics_group - 1)


def test_spread_sample_covers_every_row_range():
    rows = np.arange(1800)
    sample = spread_sample(rows, 1000)
    assert len(np.unique(sample)) == 1000 and sample[0] == 0
    assert np.diff(sample).max() <= 2                             # evenly spaced, no gap
    assert np.mean(sample >= 1200) == pytest.approx(600 / 1800, abs=0.01)
    np.testing.assert_array_equal(spread_sample(rows[:300], 1000), rows[:300])


def test_each_group_is_whitened_by_its_own_noise(two_sessions):
    """Residuals at the true poses against the truth, per group: within 10% of that group's
    simulated noise power on every shell (1 .. Nyquist - 1); the two groups' models differ
    by the sessions' factor of 5."""
    volume, particles, model, sigmas, _ = two_sessions
    subsets = np.tile([1, 2], len(particles) // 2)
    rotations = euler_to_matrix(particles.euler_deg)
    origins = particles.origins_angstrom / particles.pixel_size_angstrom
    inv = residual_noise(model, subsets, np.stack([volume, volume]), rotations, origins,
                         RefineConfig(chunk_size=128))
    assert inv.shape == (2, 17)
    for g in range(2):
        ratio = 1.0 / inv[g, 1:-1] / noise_power(model, sigmas[g])
        assert np.all(np.abs(ratio - 1.0) < 0.10), (g, ratio)


def test_the_first_noise_model_is_per_group_and_spread_over_the_stack(two_sessions):
    """The mean power holds the signal at low frequencies; where the noise dominates (the
    outer shells) each group's first model is its own noise, within 10%. The one-model
    estimate samples the whole stack: it lies between the two groups' noise, not at the
    first session's."""
    _, _, model, sigmas, _ = two_sessions
    inv = group_mean_power_whitening(model, 128)
    assert inv.shape == (2, 17)
    for g in range(2):
        ratio = 1.0 / inv[g, -5:-1] / noise_power(model, sigmas[g])
        assert np.all(np.abs(ratio - 1.0) < 0.10), (g, ratio)
    pooled = 1.0 / mean_power_whitening(model, 128)[-5:-1]
    mix = (1200 * sigmas[0] ** 2 + 600 * sigmas[1] ** 2) / 1800
    assert np.all(np.abs(pooled / noise_power(model, np.sqrt(mix)) - 1.0) < 0.10)


def test_per_group_terms_are_each_particles_own_spectrum():
    """``particle_terms`` with one spectrum per group equals, particle by particle, the terms
    with that particle's spectrum alone; one group equals the plain spectrum bit for bit."""
    rng = np.random.default_rng(2)
    d, b = 16, 6
    freqs = frequency_set(d, 7)
    spectra = (rng.standard_normal((b, d, d // 2 + 1)) + 1j * rng.standard_normal((b, d, d // 2 + 1))
               ).astype(np.complex64)
    ctf = rng.uniform(-1, 1, (b, d, d // 2 + 1)).astype(np.float32)
    inv = rng.uniform(0.2, 3.0, (3, d // 2 + 1))
    groups = np.array([2, 0, 1, 1, 0, 2])
    terms = particle_terms(spectra, ctf, inv, freqs, groups=groups)
    for i, g in enumerate(groups):
        one = particle_terms(spectra[i:i + 1], ctf[i:i + 1], inv[g], freqs)
        np.testing.assert_array_equal(terms.data[i], one.data[0])
        np.testing.assert_array_equal(terms.ctf2[i], one.ctf2[0])
        np.testing.assert_array_equal(terms.energy[i], one.energy[0])
    single = particle_terms(spectra, ctf, inv[:1], freqs)
    plain = particle_terms(spectra, ctf, inv[0], freqs)
    for name in ("data", "ctf2", "energy"):
        np.testing.assert_array_equal(getattr(single, name), getattr(plain, name))


def test_the_likelihood_scale_whitens_each_group_by_its_own_model(two_sessions):
    """Noise of each group's power, whitened by its own model, scores like one group's:
    the scale from both groups (a sample spread over the stack) is within 10% of that of
    the first group alone; a model that takes the first group's noise for both gives the
    second group's noise scores 5x the variance (a scale far below)."""
    volume, particles, model, sigmas, _ = two_sessions
    inv = np.stack([np.full(17, 1.0 / p) for p in noise_power(model, sigmas)])
    transform = prepare_transform(volume)
    freqs = frequency_set(32, 12)
    rotations = euler_to_matrix(particles.euler_deg)
    sample = spread_sample(np.arange(len(particles)), 600)
    both = likelihood_scale(model, transform, freqs, inv, rotations[sample], sample, np.random.default_rng(3))
    first = np.arange(0, 1200, 2)
    alone = likelihood_scale(model, transform, freqs, inv[0], rotations[first], first,
                             np.random.default_rng(3))
    assert abs(both / alone - 1.0) < 0.10, (both, alone)


def test_premultiplied_images_are_whitened_by_the_detector_noise(two_sessions):
    """Images premultiplied by their CTF (RELION 4) carry noise ``c^2 sigma^2`` per
    coefficient: their residual model is the detector's sigma^2 (within 10% on shells
    4 .. Nyquist - 1), not sigma^2 times the shell's mean c^2 (about half of it). (Below,
    where c^2 is small, the window spreads the neighbours' stronger noise into the shell:
    measured 1.40x and 1.15x on shells 2 and 3.)"""
    volume, particles, _, sigmas, stack = two_sessions
    first = slice(0, 1200)
    part = particles.take(first).replace(optics_group=None)
    c = ctf_2d(part.ctf, 32, part.pixel_size_angstrom)
    premultiplied = irfft_centered(rfft_centered(stack[first], 2) * c, (32, 32)).astype(np.float32)
    model = SingleParticleData(part.replace(ctf_premultiplied=np.ones(len(part), bool)),
                               lambda idx: premultiplied[idx], DIAMETER)
    idx = np.arange(len(part))
    inv = residual_whitening(model, idx, prepare_transform(volume), euler_to_matrix(part.euler_deg),
                             part.origins_angstrom / part.pixel_size_angstrom, 128)
    ratio = 1.0 / inv[4:-1] / noise_power(model, sigmas[0])
    assert np.all(np.abs(ratio - 1.0) < 0.10), ratio


def test_the_checkpoint_keeps_one_model_per_group_and_reads_old_ones():
    rng = np.random.default_rng(0)
    state = RefineState(iteration=1, rotations=np.tile(np.eye(3), (4, 1, 1)), origins_px=np.zeros((4, 2)),
                        scores=np.zeros(4), subsets=np.array([1, 2, 1, 2]),
                        references=np.zeros((2, 4, 4, 4), np.float32), resolution_angstrom=20.0,
                        inv_sigma2=rng.uniform(1, 2, (2, 3)), reference_coverage=np.zeros(0, bool))
    arrays = state.to_arrays()
    back = RefineState.from_arrays(arrays)
    np.testing.assert_array_equal(back.inv_sigma2, state.inv_sigma2)
    old = dict(arrays, inv_sigma2=state.inv_sigma2[0])          # a checkpoint of one spectrum
    np.testing.assert_array_equal(RefineState.from_arrays(old).inv_sigma2, state.inv_sigma2[:1])


def test_a_noisier_session_counts_less_in_the_insertion(two_sessions):
    """Inserted at their true poses, the merged sessions weighted by their own noise models
    (:func:`insertion_weights`: 1/sigma^2 per group) give a map nearer the truth than the same
    particles inserted at equal weight; one noise model leaves the weights alone."""
    from cryoalign.refinement.backend import SerialBackend
    from cryoalign.refinement.iteration import EStepResult, m_step
    from cryoalign.refinement.noise_model import insertion_weights
    from cryoalign.validate.fsc import fsc
    small, particles, model, sigmas, _ = two_sessions
    pixel, n = particles.pixel_size_angstrom, len(particles)
    true_inv = 1.0 / np.stack([np.full(17, noise_power(model, s)) for s in sigmas])
    weights = insertion_weights(particles, true_inv)
    groups = noise_groups(particles)
    np.testing.assert_allclose(weights[groups == 1][0] / weights[groups == 0][0],
                               (sigmas[0] / sigmas[1]) ** 2, rtol=1e-9)
    assert insertion_weights(particles, true_inv[:1]) is None
    found = EStepResult(euler_to_matrix(particles.euler_deg), particles.origins_angstrom / pixel,
                        np.zeros(n), {1: None, 2: None}, (1.0, 1.0), 0.0, 0.0)
    subsets = np.where(np.arange(n) % 2 == 0, 1, 2)
    config = RefineConfig(diameter_angstrom=DIAMETER)
    mean_fsc = {}
    for name, w in (("equal", None), ("weighted", weights)):
        built = m_step(model, model, subsets, found, config, SerialBackend(), particle_weights=w)
        average = sum(np.asarray(r, np.float64) for r in built.raw)
        mean_fsc[name] = float(np.mean(fsc(average, small, pixel).values[4:15]))
    assert mean_fsc["weighted"] > mean_fsc["equal"] + 0.01, mean_fsc
