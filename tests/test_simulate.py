"""Simulator: SNR, shift sign, seeds, CTF application, subtomogram wedges."""

from __future__ import annotations

import numpy as np

from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.fourier.transforms import rfft_centered
from cryoalign.optics.wedge import wedge_mask
from cryoalign.simulate.particles2d import SPAConfig, clean_images, random_particle_set, simulate_images
from cryoalign.simulate.subtomograms import SubtomoConfig, random_subtomo_set, simulate_subtomograms
from cryoalign.types import TiltGeometry


def test_measured_snr_is_the_requested_one(phantom_48):
    config = SPAConfig(n_particles=200, snr=0.05)
    rng = np.random.default_rng(0)
    particles = random_particle_set(config, 48, 2.0, rng)
    noisy, sigma = simulate_images(phantom_48, particles, 0.05, rng)
    clean = clean_images(phantom_48, particles)
    noise = noisy - clean
    assert abs(noise.std() - sigma) / sigma < 0.01
    assert abs(clean.var(axis=(1, 2)).mean() / noise.var() - 0.05) / 0.05 < 0.03


def test_noise_is_the_same_for_any_thread_count_and_white_across_blocks():
    from cryoalign.optics.noise import NOISE_BLOCK_VALUES, add_noise_at_snr
    clean = np.zeros((3 * NOISE_BLOCK_VALUES // 4096 + 5, 64, 64), np.float32)    # 3+ blocks
    one = add_noise_at_snr(clean, 2.0, np.random.default_rng(4), threads=1)
    two = add_noise_at_snr(clean, 2.0, np.random.default_rng(4), threads=2)
    assert np.array_equal(one, two)
    assert not np.array_equal(one, add_noise_at_snr(clean, 2.0, np.random.default_rng(5), threads=2))
    flat = one.reshape(-1)
    blocks = [flat[i:i + NOISE_BLOCK_VALUES] for i in range(0, flat.size, NOISE_BLOCK_VALUES)]
    for block in blocks:                                    # each block: N(0, 2^2)
        assert abs(block.mean()) < 5 * 2.0 / np.sqrt(block.size)
        assert abs(block.std() - 2.0) < 0.01
    # the blocks' streams are independent: no correlation between neighbouring blocks
    n = min(len(blocks[0]), len(blocks[1]))
    assert abs(np.corrcoef(blocks[0][:n], blocks[1][:n])[0, 1]) < 5 / np.sqrt(n)


def test_origin_translates_particle_by_minus_origin(phantom_48):
    rng = np.random.default_rng(1)
    particles = random_particle_set(SPAConfig(n_particles=1, max_shift_px=0.0), 48, 2.0, rng)
    centred = clean_images(phantom_48, particles, apply_ctf=False)[0]
    shifted = particles.replace(origins_angstrom=np.array([[6.0, -4.0]]))      # (3, -2) px
    moved = clean_images(phantom_48, shifted, apply_ctf=False)[0]
    # particle = projection translated by -origin: moved(x, y) = centred(x + 3, y - 2)
    expected = np.roll(centred, shift=(2, -3), axis=(0, 1))
    np.testing.assert_allclose(moved, expected, atol=1e-4 * np.abs(centred).max())


def test_same_seed_same_dataset_other_seed_differs(phantom_48):
    def make(seed):
        config = SPAConfig(n_particles=5, snr=0.1, seed=seed)
        rng = np.random.default_rng(seed)
        p = random_particle_set(config, 48, 2.0, rng)
        return p, simulate_images(phantom_48, p, 0.1, rng)[0]
    (p1, a), (p2, b), (_, c) = make(7), make(7), make(8)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(p1.euler_deg, p2.euler_deg)
    assert not np.allclose(a, c)


def test_ctf_flips_contrast_where_the_ctf_is_negative(phantom_48):
    rng = np.random.default_rng(2)
    p = random_particle_set(SPAConfig(n_particles=1, max_shift_px=0), 48, 2.0, rng)
    with_ctf = rfft_centered(clean_images(phantom_48, p)[0], 2)
    without = rfft_centered(clean_images(phantom_48, p, apply_ctf=False)[0], 2)
    from cryoalign.optics.ctf import ctf_2d
    c = ctf_2d(p.ctf, 48, 2.0)[0]
    strong = np.abs(without) > 1e-3 * np.abs(without).max()
    np.testing.assert_allclose(with_ctf[strong], (c * without)[strong],
                               atol=1e-4 * np.abs(without).max())


def test_subtomograms_have_no_signal_or_noise_in_their_missing_wedge():
    d = 24
    v = np.zeros((d, d, d))
    v[8:16, 10:14, 9:15] = 1.0
    config = SubtomoConfig(n_particles=4, snr=0.5,
                           tomograms=(TiltGeometry(-60.0, 60.0), TiltGeometry(-30.0, 50.0)))
    rng = np.random.default_rng(3)
    particles, tomo = random_subtomo_set(config, d, 5.0, rng)
    tilts = [config.tomograms[t] for t in tomo]
    subs, weights, sigma = simulate_subtomograms(v, particles, tilts, 0.5, rng)
    freqs = rfft_frequencies((d, d, d))
    for i in range(4):
        spec = rfft_centered(subs[i], 3)
        # Nyquist planes (|k_i| = 1/2) are their own mirror images, where the real
        # transform cannot follow an asymmetric wedge: leave them out
        below_nyquist = np.all([np.abs(k) < 0.5 for k in freqs], axis=0)
        missing = (wedge_mask(freqs, tilts[i]) == 0) & below_nyquist
        assert np.abs(spec[missing]).max() < 1e-5 * np.abs(spec).max()
        np.testing.assert_array_equal(weights[i], wedge_mask(freqs, tilts[i]))
    assert sigma > 0


def test_dataset_on_disk_is_the_in_memory_simulation(phantom_48, tmp_path):
    import json

    from cryoalign.io.mrc import read_images
    from cryoalign.runs.datasets import write_spa_dataset
    from cryoalign.simulate.particles2d import SIMULATION_PAD
    # more images than one chunk of the projector and one block of noise values
    config = SPAConfig(n_particles=1900, snr=0.05, seed=7)
    record = write_spa_dataset(tmp_path, phantom_48, 2.0, config)
    rng = np.random.default_rng(7)
    particles = random_particle_set(config, 48, 2.0, rng)
    in_memory, sigma = simulate_images(phantom_48, particles, 0.05, rng)
    assert record["noise_sigma"] == sigma
    np.testing.assert_array_equal(read_images(tmp_path / "particles.mrcs", np.arange(1900)), in_memory)
    saved = json.loads((tmp_path / "simulation.json").read_text())
    assert saved["projector"] == {"interpolation": "trilinear", "pad": SIMULATION_PAD}


def test_shifted_real_is_the_inverse_of_the_shifted_weighted_spectrum(rng):
    from cryoalign.fourier.transforms import irfft_centered, phase_shift, shifted_real
    for shape in ((5, 16, 9), (3, 12, 12, 7)):
        spectrum = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)
        shift = rng.uniform(-4, 4, (shape[0], len(shape) - 1))
        weights = rng.uniform(-1, 1, shape).astype(np.float32)
        expected = irfft_centered(phase_shift(spectrum, shift) * weights, shape[1:-1] + (shape[-2],))
        got = shifted_real(spectrum, shift, weights)
        assert np.abs(got - expected).max() < 1e-5 * np.abs(expected).max()
        assert np.array_equal(phase_shift(spectrum, shift, weights), phase_shift(spectrum, shift) * weights)
