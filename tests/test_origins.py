"""Origins carry over (issue 33 §2): the STAR's origins are the first centres of every origin
search, ``--offset-range`` is relative to them, and a Gaussian prior keeps origins near the
ones the particles came with."""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.align.search import log_posterior
from cryoalign.io.relion import read_particles, write_particles
from cryoalign.refinement.origins import offset_sigma_px
from cryoalign.validate.poses import evaluate_poses


@pytest.fixture(scope="module")
def off_centre(small_spa_dataset):
    """300 CFTR particles at 32 px (6 Å/px), SNR 0.5, up to ±6 px off centre, and a STAR
    carrying their origins from an "earlier step" (the true ones plus 0.7 px noise per axis)
    and no angles."""
    folder = small_spa_dataset(n=300, snr=0.5, seed=21, max_shift_px=6.0, private="origins")
    truth = read_particles(folder / "sim" / "particles.star")
    noisy = truth.origins_angstrom + 0.7 * truth.pixel_size_angstrom * np.random.default_rng(1).normal(
        size=truth.origins_angstrom.shape)
    write_particles(folder / "sim" / "earlier.star",
                    truth.replace(euler_deg=np.zeros_like(truth.euler_deg), origins_angstrom=noisy))
    return folder, truth


def test_particles_off_centre_refine_from_the_stars_origins(off_centre):
    """With a ±2 px offset range, particles up to 6 px off centre are found from the origins in
    the STAR (an absolute ±2 px box, as before, cannot reach them), and the origins come back
    within a pixel of the truth."""
    import cryoalign
    folder, truth = off_centre
    result = cryoalign.refine(folder / "sim" / "earlier.star", folder / "start.mrc", diameter_angstrom=170,
                              max_shift_px=2.0, max_iter=2, threads=2, chunk_size=150)
    errors = evaluate_poses(result.particles, truth).summary()
    assert errors["median_angular_error_deg"] < 5.0
    assert errors["median_shift_error_angstrom"] < 0.5 * truth.pixel_size_angstrom
    assert errors["p90_shift_error_angstrom"] < 1.0 * truth.pixel_size_angstrom
    far = np.linalg.norm(truth.origins_angstrom, axis=1) / truth.pixel_size_angstrom > 4.0
    assert far.sum() > 30                                   # many particles beyond any ±2-4 px box
    shift = np.linalg.norm(result.particles.origins_angstrom - truth.origins_angstrom, axis=1)
    assert np.median(shift[far]) < 0.5 * truth.pixel_size_angstrom


def test_the_origin_prior_is_a_gaussian_around_the_input_origin():
    """``log_posterior``'s origin term against the Gaussian log-density written out here."""
    rng = np.random.default_rng(3)
    b, s, k = 4, 5, 3
    scores = rng.uniform(0, 2, (b, s, k))
    rotations = np.tile(np.eye(3), (b, k, 1, 1))
    origins = rng.normal(0, 2, (b, s, 2))
    centre, sigma = rng.normal(0, 1, (b, 2)), 1.3
    got = log_posterior(scores, rotations, None, 0.7, origins, (centre, 1 / sigma ** 2))
    for i in range(b):
        for j in range(s):
            d2 = np.sum((origins[i, j] - centre[i]) ** 2)
            np.testing.assert_allclose(got[i, j], 0.5 * 0.7 * scores[i, j] ** 2 - d2 / (2 * sigma ** 2))
    with pytest.raises(ValueError):
        log_posterior(scores, rotations, None, 0.7, None, (centre, 1.0))


def test_the_prior_width_is_the_rms_distance_from_the_input_per_axis():
    rng = np.random.default_rng(5)
    given = rng.normal(0, 3, (4000, 2))
    found = given + rng.normal(0, 0.8, given.shape)
    assert offset_sigma_px(found, given, 0.5) == pytest.approx(0.8, rel=0.05)
    assert offset_sigma_px(given, given, 0.5) == 0.25               # half a step at least
