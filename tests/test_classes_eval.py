"""Classes against simulated truth: one-to-one matching, junk error rates, the oracle."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import blob_phantom

from cryoalign.fourier.slicing import prepare_transform
from cryoalign.fourier.transforms import rfft_centered
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.optics.ctf import ctf_2d
from cryoalign.runs.class_truth import mixture_oracle
from cryoalign.runs.mixture_dataset import write_mixture_dataset
from cryoalign.simulate.mixture import MixtureConfig
from cryoalign.simulate.particles2d import SPAConfig, clean_images, random_particle_set
from cryoalign.validate.classes import (
    junk_error_rates,
    matched_assignment,
    state_log_likelihoods,
    white_inv_sigma2,
)


def test_matched_assignment_undoes_a_hand_built_permutation():
    true = np.repeat([1, 2, 3], 10)
    relabel = {1: 7, 2: 4, 3: 5}                       # state -> class label
    assigned = np.array([relabel[s] for s in true])
    assigned[:2] = 4                                   # two of state 1 in state 2's class
    assigned[25] = 9                                   # one of state 3 in an extra class
    match = matched_assignment(assigned, true)
    assert match.mapping == relabel
    assert match.accuracy == pytest.approx(27 / 30)
    assert match.recall == pytest.approx({1: 0.8, 2: 1.0, 3: 0.9})
    assert match.classes.tolist() == [4, 5, 7, 9]
    assert match.confusion.tolist() == [[2, 0, 8, 0], [10, 0, 0, 0], [0, 9, 0, 1]]
    junk = np.r_[true, [0, 0]]
    left_out = matched_assignment(np.r_[assigned, [5, 5]], junk, include=junk > 0)
    assert left_out.mapping == relabel and left_out.accuracy == match.accuracy


def test_matched_assignment_is_the_best_permutation(rng):
    for _ in range(20):
        true = rng.integers(1, 4, 60)
        assigned = np.where(rng.random(60) < 0.5, true, rng.integers(1, 5, 60))
        best = max(sum(np.sum((true == s) & (assigned == c)) for s, c in zip((1, 2, 3), perm))
                   for perm in itertools.permutations(np.unique(assigned), 3))
        assert matched_assignment(assigned, true).accuracy == pytest.approx(best / 60)


def test_more_states_than_classes_leaves_a_state_unmatched():
    match = matched_assignment(np.array([1, 1, 1, 1]), np.array([1, 1, 2, 2]))
    assert len(match.mapping) == 1 and match.accuracy == 0.5
    assert sorted(match.recall.values()) == [0.0, 1.0]


def test_junk_error_rates():
    kind = np.array(["none"] * 6 + ["noise"] * 4 + ["protein"] * 2)
    flagged = np.array([1, 0, 0, 0, 0, 0, 1, 1, 1, 0, 1, 0], bool)
    rates = junk_error_rates(flagged, kind)
    assert rates == pytest.approx({"noise": 0.75, "protein": 0.5, "junk": 4 / 6,
                                   "good_flagged": 1 / 6})


def test_oracle_log_likelihood_is_the_real_space_gaussian_one(rng):
    """LL_1 - LL_2 against ``[|x - c_2|^2 - |x - c_1|^2] / (2 sigma^2)`` in real space."""
    d, pixel = 32, 4.0
    maps = [blob_phantom(d, seed=1), blob_phantom(d, seed=2)]
    particles = random_particle_set(SPAConfig(n_particles=40, snr=None), d, pixel, rng)
    clean = [clean_images(m, particles).astype(np.float64) for m in maps]
    sigma = float(np.sqrt(clean[0].var(axis=(1, 2)).mean() / 0.5))       # SNR 0.5
    images = clean[0] + sigma * rng.standard_normal(clean[0].shape)
    ctf = ctf_2d(particles.ctf, d, pixel)
    ll = state_log_likelihoods(rfft_centered(images.astype(np.float32), 2), ctf,
                               euler_to_matrix(particles.euler_deg),
                               particles.origins_angstrom / pixel,
                               [prepare_transform(m) for m in maps], white_inv_sigma2(sigma, d))
    # the mean is scored nowhere (no DC term): compare mean-free residuals
    residual = [((images - c) - (images - c).mean(axis=(1, 2), keepdims=True)) for c in clean]
    expected = ((residual[1] ** 2).sum((1, 2)) - (residual[0] ** 2).sum((1, 2))) / (2 * sigma ** 2)
    got = ll[:, 0] - ll[:, 1]
    assert np.mean(got > 0) > 0.9
    slope = (got @ expected) / (expected @ expected)
    assert slope == pytest.approx(1.0, abs=0.03)
    assert np.corrcoef(got, expected)[0, 1] > 0.999


def test_oracle_on_a_high_snr_two_state_mixture(tmp_path):
    maps = [blob_phantom(32, seed=1).astype(np.float32), blob_phantom(32, seed=2).astype(np.float32)]
    mixture = MixtureConfig((25, 15), junk_noise=5, junk_protein=5)
    write_mixture_dataset(tmp_path, maps, 4.0, mixture, SPAConfig(n_particles=50, snr=1.0, seed=2))
    oracle = mixture_oracle(tmp_path)
    assert len(oracle.indices) == 40 and oracle.match.mapping == {1: 1, 2: 2}
    assert oracle.match.accuracy == 1.0
    posterior = oracle.result.posteriors()
    np.testing.assert_allclose(posterior.sum(axis=1), 1.0)
    assert np.all(posterior.max(axis=1) > 0.99)
