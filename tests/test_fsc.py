"""FSC against a brute-force computation and against the analytic signal-plus-noise value."""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.types import FSCCurve
from cryoalign.validate.fsc import fsc, ssnr_from_half_fsc


def brute_force_fsc(a, b):
    """Full complex FFT, integer shells round(|k| D), plain loops over shells."""
    d = a.shape[0]
    fa, fb = np.fft.fftn(a), np.fft.fftn(b)
    k = np.fft.fftfreq(d) * d
    kz, ky, kx = np.meshgrid(k, k, k, indexing="ij")
    shells = np.rint(np.sqrt(kx ** 2 + ky ** 2 + kz ** 2)).astype(int)
    out = []
    for s in range(d // 2 + 1):
        m = shells == s
        out.append(np.real(np.sum(fa[m] * np.conj(fb[m])))
                   / np.sqrt(np.sum(np.abs(fa[m]) ** 2) * np.sum(np.abs(fb[m]) ** 2)))
    return np.array(out)


def test_matches_brute_force(rng):
    a = rng.standard_normal((24, 24, 24))
    b = a + 2.0 * rng.standard_normal((24, 24, 24))
    np.testing.assert_allclose(fsc(a, b, 1.0).values, brute_force_fsc(a, b), atol=1e-10)


def test_signal_plus_independent_noise_gives_snr_over_snr_plus_one(rng, phantom_48):
    # two noisy copies of white "signal": FSC = S/(S+N) in every shell
    d = 48
    signal = rng.standard_normal((d, d, d))
    n1, n2 = rng.standard_normal((2, d, d, d)) * np.sqrt(3.0)     # SNR 1/3
    values = fsc(signal + n1, signal + n2, 1.0).values[8:]     # shells of >= 800 coefficients
    np.testing.assert_allclose(values, 0.25, atol=0.06)
    assert abs(values.mean() - 0.25) < 0.01


def test_identical_maps_and_frequency_axis(phantom_48):
    c = fsc(phantom_48, phantom_48, 2.5)
    np.testing.assert_allclose(c.values[1:], 1.0)
    assert c.frequency_per_angstrom[-1] == pytest.approx(1 / 5.0)   # Nyquist 2 x 2.5 Å


def test_resolution_interpolates_the_first_crossing():
    f = np.arange(11) / (20 * 1.0)
    values = np.array([1, 1, 1, 0.9, 0.7, 0.3, 0.2, 0.6, 0.1, 0.0, 0.0])
    c = FSCCurve(values, f, 1.0)
    # 0.5 crossed between shells 4 (0.7) and 5 (0.3) at shell 4.5
    assert c.resolution_angstrom(0.5) == pytest.approx(20 / 4.5)
    assert c.resolution_angstrom(0.05) == pytest.approx(20 / 8.5)
    assert FSCCurve(np.ones(11), f, 1.0).resolution_angstrom(0.143) == pytest.approx(2.0)


def test_ssnr_relation():
    assert ssnr_from_half_fsc(np.array([0.5]), full_map=False)[0] == pytest.approx(1.0)
    # full-map FSC' = 2F/(1+F): F = 1/3 -> 1/2 -> SSNR 1
    assert ssnr_from_half_fsc(np.array([1 / 3]))[0] == pytest.approx(1.0)


def test_directional_fsc_sees_a_missing_wedge(rng):
    """A map missing a ±30° wedge around z has FSC ~0 against the truth along z only."""
    from cryoalign.fourier.frequencies import rfft_frequencies
    from cryoalign.fourier.transforms import irfft_centered, rfft_centered
    from cryoalign.optics.wedge import wedge_mask
    from cryoalign.types import TiltGeometry
    d = 32
    truth = rng.standard_normal((d, d, d))
    wedged = irfft_centered(rfft_centered(truth, 3) * wedge_mask(rfft_frequencies((d,) * 3),
                                                                 TiltGeometry(-60, 60)), (d,) * 3)
    along_z = fsc(wedged, truth, 1.0, cone_axis=(0, 0, 1), cone_half_angle_deg=20).values[3:]
    along_x = fsc(wedged, truth, 1.0, cone_axis=(1, 0, 0), cone_half_angle_deg=20).values[3:]
    assert np.all(along_x > 0.99)
    assert np.all(np.abs(along_z) < 0.2)
