"""The reference's Fourier coverage and the constrained score over W_particle ∩ R W_reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cryoalign.align.coverage import (
    coverage_from_centered_volume,
    coverage_from_weights,
    coverage_transform,
    sample_coverage,
)
from cryoalign.align.scoring import (
    frequency_set,
    particle_terms,
    reference_block,
    score_against_set,
    score_per_particle,
    shift_phases,
    shifted_particles,
)
from cryoalign.fourier.frequencies import centered_frequencies
from cryoalign.optics.wedge import wedge_mask
from cryoalign.types import TiltGeometry

D = 24


def _wedge_box(tilt: TiltGeometry) -> np.ndarray:
    return wedge_mask(centered_frequencies((D, D, D)), tilt)


def test_rotated_coverage_is_the_wedge_at_back_rotated_frequencies():
    """Sampling the coverage of a wedge at particle-frame k for pose A must give the wedge
    of the reference frame at A^T k (computed here directly from the wedge formula)."""
    tilt = TiltGeometry(-50.0, 40.0, axis_angle_deg=20.0)
    cov = coverage_transform(coverage_from_centered_volume(_wedge_box(tilt), 2), 2)
    freqs = frequency_set(D, 10, ndim=3)
    rot = Rotation.random(5, random_state=3).as_matrix()
    got = sample_coverage(cov, rot, freqs.points)
    for a, g in zip(rot, got):
        k_ref = freqs.points @ a                              # rows: A^T k
        u = k_ref[:, 0] * np.cos(np.radians(20)) + k_ref[:, 1] * np.sin(np.radians(20))
        theta = np.degrees(np.arctan2(-k_ref[:, 2], u))
        theta = np.where(theta > 90, theta - 180, np.where(theta <= -90, theta + 180, theta))
        # the D-grid weight is resampled by nearest frequency: allow 1.5 px from the edges
        margin = np.degrees(1.5 / (np.hypot(u, k_ref[:, 2]) * D + 1e-9))
        clear = (np.abs(theta - (-50)) > margin) & (np.abs(theta - 40) > margin)
        expected = (theta >= -50) & (theta <= 40)
        assert clear.mean() > 0.5
        np.testing.assert_array_equal(g[clear].astype(bool), expected[clear])


def test_coverage_from_weights_thresholds_each_shell():
    dp = 16
    w = np.ones((dp, dp, dp // 2 + 1))
    w[:, :, 3] = 0.01                        # a low-weight plane: unmeasured
    w[0] = 0                                 # an empty plane
    cov = coverage_from_weights(w)
    assert not cov[:, :, 3].any() and not cov[0].any()
    assert cov[1:, :, :3].all()




@pytest.mark.parametrize("with_coverage", [False, True])
def test_constrained_score_equals_the_sum_written_out(rng, with_coverage):
    b, m, s = 3, 4, 2
    freqs = frequency_set(D, 8, ndim=3)
    p = len(freqs.flat_index)
    grid = (b, D, D, D // 2 + 1)
    spectra = (rng.standard_normal(grid) + 1j * rng.standard_normal(grid)).astype(np.complex64)
    weights = (rng.random(grid) > 0.3).astype(np.float32)          # each particle's W
    inv_sigma2 = rng.uniform(0.5, 2.0, D)
    y = (rng.standard_normal((m, p)) + 1j * rng.standard_normal((m, p))).astype(np.complex64)
    cover = (rng.random((m, p)) > 0.4).astype(np.float32) if with_coverage else None
    origins = rng.uniform(-2, 2, (s, 3))
    terms = particle_terms(spectra, weights, inv_sigma2, freqs)
    got = score_against_set(terms, shifted_particles(terms, shift_phases(freqs, origins)),
                            reference_block(y, cover))                          # (M, B, S)
    per = score_per_particle(terms, shift_phases(freqs, origins), np.broadcast_to(y, (b, m, p)),
                             None if cover is None else np.broadcast_to(cover, (b, m, p)))
    for n in range(b):
        x = spectra[n].ravel()[freqs.flat_index]
        c = weights[n].ravel()[freqs.flat_index]
        w = inv_sigma2[freqs.shell]
        for j in range(m):
            om = np.ones(p) if cover is None else cover[j]
            for k, o in enumerate(origins):
                data = c * x * np.exp(-2j * np.pi * freqs.points @ o) * w
                expected = np.real(np.sum(om * data * np.conj(y[j]))) / np.sqrt(
                    np.sum(om * c ** 2 * np.abs(y[j]) ** 2 * w))
                if cover is not None:
                    e = np.abs(c * x) ** 2 * w
                    expected *= np.sqrt(e.sum() / np.sum(om * e))
                assert got[j, n, k] == pytest.approx(expected, rel=2e-4)
                assert per[n, k, j] == pytest.approx(expected, rel=2e-4)
