"""CTF against an independent transcription of RELION's ctf.h and physical properties."""

from __future__ import annotations

import numba
import numpy as np

from cryoalign.optics.ctf import ctf_2d, ctf_values, electron_wavelength_angstrom
from cryoalign.types import CTFParams


def relion_ctf_h(x, y, u, v, angle_deg, kv, cs_mm, q0, phase_deg=0.0, bfac=0.0, scale=1.0):
    """RELION's CTF::getCTF written out the way ctf.h does it (K1..K5, deltaf < 0 underfocus)."""
    local_kv = kv * 1e3
    lam = 12.2643247 / np.sqrt(local_kv * (1.0 + local_kv * 0.978466e-6))
    cs = cs_mm * 1e7
    k1 = np.pi * lam
    k2 = np.pi / 2 * cs * lam ** 3
    k3 = np.arctan(q0 / np.sqrt(1 - q0 * q0))
    k4 = -bfac / 4.0
    k5 = np.deg2rad(phase_deg)
    u2 = x * x + y * y
    ellipsoid_ang = np.arctan2(y, x)
    deltaf = -((u + v) / 2 + (u - v) / 2 * np.cos(2 * (ellipsoid_ang - np.deg2rad(angle_deg))))
    argument = k1 * deltaf * u2 + k2 * u2 * u2 - k5 - k3
    return -scale * np.sin(argument) * np.exp(k4 * u2)


def test_matches_relion_formula(rng):
    n = 6
    p = CTFParams(defocus_u_angstrom=rng.uniform(8000, 30000, n),
                  defocus_v_angstrom=rng.uniform(8000, 30000, n),
                  defocus_angle_deg=rng.uniform(0, 180, n), voltage_kv=rng.choice([200., 300.], n),
                  cs_mm=rng.uniform(0, 3, n), amplitude_contrast=rng.uniform(0.05, 0.2, n),
                  phase_shift_deg=rng.uniform(0, 90, n), bfactor_angstrom2=rng.uniform(0, 100, n),
                  scale=rng.uniform(0.5, 1.0, n))
    kx, ky = rng.uniform(-0.25, 0.25, (2, 50))
    ours = ctf_values(kx, ky, p)
    for i in range(n):
        ref = relion_ctf_h(kx, ky, p.defocus_u_angstrom[i], p.defocus_v_angstrom[i],
                           p.defocus_angle_deg[i], p.voltage_kv[i], p.cs_mm[i],
                           p.amplitude_contrast[i], p.phase_shift_deg[i],
                           p.bfactor_angstrom2[i], p.scale[i])
        np.testing.assert_allclose(ours[i], ref, atol=1e-12)


def test_wavelength_300kv():
    # 300 kV electrons: 0.019687 Å (standard relativistic value)
    assert abs(float(electron_wavelength_angstrom(300.0)) - 0.019687) < 2e-6


def test_zero_frequency_is_amplitude_contrast_and_positive():
    p = CTFParams.constant(1, amplitude_contrast=0.07)
    c = ctf_2d(p, 32, 2.0)
    assert abs(c[0, 0, 0] - 0.07) < 1e-6


def test_first_zero_matches_analytic_position():
    # Cs = 0, Q0 -> 0: first zero where pi lambda df k^2 = pi
    p = CTFParams.constant(1, defocus_u_angstrom=20000.0, cs_mm=0.0, amplitude_contrast=1e-9)
    lam = float(electron_wavelength_angstrom(300.0))
    k0 = np.sqrt(1.0 / (lam * 20000.0))
    vals = ctf_values(np.array([0.98 * k0, 1.02 * k0]), np.zeros(2), p)[0]
    assert vals[0] > 0 > vals[1]


def test_astigmatism_axis_uses_defocus_u():
    p = CTFParams.constant(1, defocus_u_angstrom=10000.0, defocus_v_angstrom=20000.0,
                           defocus_angle_deg=30.0)
    k = 0.05
    a = np.deg2rad(30.0)
    along_u = ctf_values(np.array([k * np.cos(a)]), np.array([k * np.sin(a)]), p)[0]
    iso_u = ctf_values(np.array([k]), np.array([0.0]), CTFParams.constant(1, defocus_u_angstrom=10000.0))[0]
    np.testing.assert_allclose(along_u, iso_u, atol=1e-12)


def test_ctf_2d_within_a_radius_is_the_full_ctf_there_and_zero_beyond(rng):
    from cryoalign.fourier.frequencies import rfft_frequencies
    from cryoalign.optics.ctf import ctf_2d
    n = 3
    params = CTFParams(defocus_u_angstrom=rng.uniform(8000, 30000, n),
                       defocus_v_angstrom=rng.uniform(8000, 30000, n),
                       defocus_angle_deg=rng.uniform(0, 180, n), voltage_kv=np.full(n, 300.0),
                       cs_mm=np.full(n, 2.7), amplitude_contrast=np.full(n, 0.1),
                       phase_shift_deg=np.zeros(n), bfactor_angstrom2=np.zeros(n), scale=np.ones(n))
    full = ctf_2d(params, 64, 1.5)
    cut = ctf_2d(params, 64, 1.5, max_frequency=0.2)
    ky, kx = rfft_frequencies((64, 64))
    inside = np.broadcast_to(kx ** 2 + ky ** 2 <= 0.04, full.shape)
    assert 0.1 < inside.mean() < 0.2                       # pi 0.2^2 of the half plane
    np.testing.assert_array_equal(cut[inside], full[inside])
    assert not cut[~inside].any() and np.abs(full[~inside]).max() > 0.5


def test_polynomial_sine_and_phasors_are_numpys():
    from cryoalign.fourier.phasors import phasors, sine

    @numba.njit
    def sines(angles):
        out = np.empty_like(angles)
        for i in range(angles.size):
            out[i] = sine(angles[i])
        return out
    angles = np.concatenate([np.linspace(-7.0, 7.0, 100_001), np.linspace(-2e4, 2e4, 400_001),
                             np.pi / 2 * np.arange(-40, 41)])
    assert np.all(np.abs(sines(angles) - np.sin(angles)) <= 1e-15 + 2e-16 * np.abs(angles))
    turns = np.random.default_rng(0).uniform(-300, 300, (7, 1000))
    expected = np.exp(-2j * np.pi * turns)
    got = phasors(turns)
    assert got.shape == turns.shape and got.dtype == np.complex64
    assert np.abs(got - expected).max() < 2e-7          # complex64 rounding of the exact value
