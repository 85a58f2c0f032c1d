"""The E-step's noise model: residuals against the reference, against the known noise."""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.fourier.filters import fourier_crop, soft_sphere_mask
from cryoalign.fourier.slicing import prepare_transform
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.refinement.noise_model import mean_power_whitening, residual_whitening
from cryoalign.refinement.particle_data import SingleParticleData
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set, simulate_images

DIAMETER = 170.0


@pytest.fixture(scope="module")
def noisy_particles(cftr_map):
    """600 CFTR images at 32 px (6 Å/px) with CTF, SNR 0.5, and the noise sigma used."""
    volume, pixel = cftr_map
    small = fourier_crop(volume, 32)
    rng = np.random.default_rng(4)
    particles = random_particle_set(SPAConfig(n_particles=600, snr=0.5, max_shift_px=2.0), 32,
                                    2 * pixel, rng)
    images, sigma = simulate_images(small, particles, 0.5, rng)
    model = SingleParticleData(particles, lambda idx: images[idx], DIAMETER)
    return small, particles, model, sigma


def expected_noise_power(model, sigma: float) -> float:
    """White noise of std ``sigma`` times the soft disc, unnormalised 2D DFT: every
    coefficient has mean power ``sigma^2 sum_pixels mask^2``."""
    d, pixel = model.particles.box_size, model.particles.pixel_size_angstrom
    disc = soft_sphere_mask(d, 0.5 * DIAMETER / pixel, 3.0, ndim=2)
    return sigma ** 2 * float(np.sum(disc.astype(np.float64) ** 2))


@pytest.mark.parametrize("reference_scale", [1.0, 3.7])
def test_residual_noise_matches_the_simulated_noise_on_every_shell(noisy_particles, reference_scale):
    volume, particles, model, sigma = noisy_particles
    idx = np.arange(len(particles))
    transform = prepare_transform(volume * reference_scale)
    inv = residual_whitening(model, idx, transform, euler_to_matrix(particles.euler_deg),
                             particles.origins_angstrom / particles.pixel_size_angstrom, 128)
    ratio = (1.0 / inv[1:-1]) / expected_noise_power(model, sigma)   # shells 1 .. Nyquist - 1
    assert np.all(np.abs(ratio - 1.0) < 0.08), ratio


def test_the_mean_power_counts_the_low_frequency_signal_as_noise(noisy_particles):
    """Why residuals: at SNR 0.5 the first estimate (the mean power) is several times the
    noise at low frequencies, and close to it near Nyquist."""
    _, _, model, sigma = noisy_particles
    ratio = (1.0 / mean_power_whitening(model, 128)[1:-1]) / expected_noise_power(model, sigma)
    assert ratio[:4].max() > 2.0
    assert abs(ratio[-3:].mean() - 1.0) < 0.15


def test_residuals_at_wrong_poses_count_the_unexplained_signal(noisy_particles):
    """Poses turned by 90° leave the signal in the residual: the estimate exceeds the noise
    where the signal is strong (the estimate is not a constant)."""
    volume, particles, model, sigma = noisy_particles
    idx = np.arange(len(particles))
    turn = euler_to_matrix(np.array([[0.0, 90.0, 0.0]]))[0]
    inv = residual_whitening(model, idx, prepare_transform(volume),
                             euler_to_matrix(particles.euler_deg) @ turn,
                             particles.origins_angstrom / particles.pixel_size_angstrom, 128)
    ratio = (1.0 / inv[1:-1]) / expected_noise_power(model, sigma)
    assert ratio[:4].max() > 1.5


def test_the_mean_power_of_subtomograms_counts_only_their_measured_coefficients():
    """White noise seen through a ±45° missing wedge (half of Fourier space unmeasured): the
    noise power per measured coefficient is that of the noise, not half of it (which is
    what averaging the wedge's empty coefficients in would give)."""
    from cryoalign.fourier.frequencies import rfft_frequencies
    from cryoalign.optics.wedge import wedge_mask
    from cryoalign.refinement.particle_data import SubtomogramData
    from cryoalign.types import TiltGeometry
    d, pixel, sigma = 24, 6.0, 1.5
    particles = random_particle_set(SPAConfig(n_particles=40), d, pixel, np.random.default_rng(0))
    noise = sigma * np.random.default_rng(1).standard_normal((40, d, d, d)).astype(np.float32)
    wedge = wedge_mask(rfft_frequencies((d,) * 3), TiltGeometry(-45.0, 45.0)).astype(np.float32)
    model = SubtomogramData(particles, lambda idx: noise[idx],
                            lambda idx: np.repeat(wedge[None], len(idx), 0), diameter_angstrom=120.0)
    sphere = soft_sphere_mask(d, 0.5 * 120.0 / pixel, 3.0, ndim=3)
    expected = sigma ** 2 * float(np.sum(sphere.astype(np.float64) ** 2))
    assert 0.4 < wedge.mean() < 0.6
    ratio = (1.0 / mean_power_whitening(model, 16)[2:-1]) / expected
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio
