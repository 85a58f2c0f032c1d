"""Missing-wedge masks and tilt-sampled 3D CTFs: geometry checked against the tilt planes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cryoalign.fourier.frequencies import centered_frequencies, rfft_frequencies
from cryoalign.optics.wedge import ctf_3d, wedge_mask
from cryoalign.types import CTFParams, TiltGeometry


def plane_points(theta_deg, axis_deg=0.0, n=200, seed=0):
    """Random frequencies inside the central plane measured at tilt theta (independent
    construction: the z=0 plane rotated by theta about the tilt axis)."""
    r = np.random.default_rng(seed)
    pts = np.concatenate([r.uniform(-0.45, 0.45, (n, 2)), np.zeros((n, 1))], axis=1)
    axis = np.array([-np.sin(np.deg2rad(axis_deg)), np.cos(np.deg2rad(axis_deg)), 0.0])
    rot = Rotation.from_rotvec(axis * np.deg2rad(theta_deg)).as_matrix()
    k = pts @ (Rotation.from_rotvec([0, 0, np.deg2rad(axis_deg)]).as_matrix().T) @ rot.T
    return k[:, 2], k[:, 1], k[:, 0]          # array-axis order (kz, ky, kx)


@pytest.mark.parametrize("axis_deg", [0.0, 35.0])
def test_mask_contains_measured_planes_and_excludes_missing(axis_deg):
    tilt = TiltGeometry(-50.0, 60.0, axis_deg)
    for theta in (-49.0, 0.0, 30.0, 59.0):
        assert wedge_mask(plane_points(theta, axis_deg), tilt).all(), theta
    for theta in (-70.0, 75.0, 89.0):
        m = wedge_mask(plane_points(theta, axis_deg), tilt)
        assert m.mean() < 0.1, theta               # only points close to the axis line


def test_measured_fraction_matches_tilt_range():
    d = 64
    for lo, hi in [(-60.0, 60.0), (-45.0, 65.0), (-30.0, 30.0)]:
        m = wedge_mask(centered_frequencies((d, d, d)), TiltGeometry(lo, hi))
        kz, ky, kx = centered_frequencies((d, d, d))
        shell = (kx ** 2 + ky ** 2 + kz ** 2 > 0.2 ** 2) & (kx ** 2 + ky ** 2 + kz ** 2 < 0.45 ** 2)
        assert abs(m[shell].mean() - (hi - lo) / 180.0) < 0.02


def test_mask_is_centrosymmetric_and_dc_measured():
    d = 32
    m = wedge_mask(centered_frequencies((d, d, d)), TiltGeometry(-45.0, 65.0))
    inner = m[1:, 1:, 1:]
    np.testing.assert_array_equal(inner, inner[::-1, ::-1, ::-1])
    assert m[d // 2, d // 2, d // 2] == 1


def test_rfft_and_full_layouts_agree():
    d = 16
    tilt = TiltGeometry(-40.0, 55.0)
    half = wedge_mask(rfft_frequencies((d, d, d)), tilt)
    full = np.fft.ifftshift(wedge_mask(centered_frequencies((d, d, d)), tilt))
    # the kx Nyquist column is +1/2 in rfft order and -1/2 in fft order: compare below it
    np.testing.assert_array_equal(half[:, :, : d // 2], full[:, :, : d // 2])


def test_ctf3d_zero_outside_wedge_and_equals_2d_ctf_on_zero_tilt_plane():
    d = 32
    tilt = TiltGeometry(-60.0, 60.0, 0.0, 3.0)
    ctf = CTFParams.constant(1, defocus_u_angstrom=20000.0)
    freqs = rfft_frequencies((d, d, d))
    c3 = ctf_3d(freqs, tilt, ctf, 4.0)
    assert np.all(c3[wedge_mask(freqs, tilt) == 0] == 0)
    from cryoalign.optics.ctf import ctf_2d
    np.testing.assert_allclose(c3[0], ctf_2d(ctf, d, 4.0)[0], atol=1e-6)
