"""The log-likelihood's scale: noise boxes of the right power, and beta against theory."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import blob_phantom

from cryoalign.align.scoring import frequency_set
from cryoalign.fourier.filters import soft_sphere_mask
from cryoalign.fourier.frequencies import shell_index
from cryoalign.fourier.slicing import prepare_transform
from cryoalign.fourier.transforms import rfft_centered
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.refinement.calibration import likelihood_scale, noise_like_particles
from cryoalign.refinement.particle_data import SingleParticleData
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set
from cryoalign.simulate.poses import random_euler_deg

D, PIXEL = 32, 4.0


def test_masked_noise_boxes_have_the_noise_models_power(rng):
    mask = soft_sphere_mask(D, 11.0, 3.0, ndim=2)
    inv_sigma2 = 1.0 / np.linspace(5.0, 1.0, D // 2 + 1)          # coloured: 5 at DC to 1 at Nyquist
    boxes = noise_like_particles(D, 2, mask, inv_sigma2, 2000, rng)
    power = np.abs(rfft_centered(boxes * mask, 2)) ** 2
    shells = shell_index((D, D))
    measured = np.array([power[:, shells == s].mean() for s in range(2, D // 2)])
    np.testing.assert_allclose(measured, 1.0 / inv_sigma2[2:D // 2], rtol=0.08)


def _model(diameter: float, rng) -> SingleParticleData:
    particles = random_particle_set(SPAConfig(n_particles=800, snr=1.0, apply_ctf=False), D, PIXEL, rng)
    return SingleParticleData(particles, lambda idx: None, diameter, apply_ctf=False)


@pytest.mark.parametrize("diameter", [10_000.0, 100.0])
def test_beta_is_twice_the_masks_energy_fraction(rng, diameter):
    """Without CTF and with the prediction inside the mask, the half-plane score of white
    noise has variance ``D^2 / (2 sum mask^2)``: ``beta = 2 sum mask^2 / D^2`` (2 without a
    mask). The phantom (radius about 10 px) lies inside the 100 Å (12.5 px) disc."""
    model = _model(diameter, rng)
    volume = blob_phantom(D, seed=3) * soft_sphere_mask(D, 9.0, 2.0)
    inv_sigma2 = np.full(D // 2 + 1, 0.5)
    idx = np.arange(len(model.particles))
    rotations = euler_to_matrix(random_euler_deg(len(idx), rng))
    beta = likelihood_scale(model, prepare_transform(volume), frequency_set(D, D // 2 - 1), inv_sigma2,
                            rotations, idx, rng)
    expected = 2.0 * float(np.sum(model.mask.astype(np.float64) ** 2)) / D ** 2
    assert beta == pytest.approx(expected, rel=0.12)
