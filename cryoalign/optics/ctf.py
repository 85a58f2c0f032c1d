"""RELION's contrast transfer function (``src/ctf.h``), positive at zero frequency.

``CTF(k) = -scale * exp(-B k^2 / 4) * sin(gamma)`` with
``gamma = -pi lambda df(theta) k^2 + (pi/2) Cs lambda^3 k^4 - phase_shift - atan(Q0/sqrt(1-Q0^2))``
and ``df(theta) = (U+V)/2 + (U-V)/2 cos 2(theta - defocus_angle)``, ``theta`` the angle of
``k`` from the x axis, ``k`` in 1/Å, defocus positive for underfocus. ASPIRE, cryoJAX and
cryoDRGN use the opposite overall sign.
"""

from __future__ import annotations

import numpy as np

from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.types import CTFParams


def electron_wavelength_angstrom(voltage_kv: np.ndarray | float) -> np.ndarray:
    """Relativistic electron wavelength in Å for an accelerating voltage in kV."""
    v = np.asarray(voltage_kv, dtype=np.float64) * 1e3
    return 12.2643247 / np.sqrt(v * (1.0 + v * 0.978466e-6))


def ctf_values(kx_per_angstrom: np.ndarray, ky_per_angstrom: np.ndarray,
               ctf: CTFParams) -> np.ndarray:
    """CTF of each particle at the given frequencies.

    Parameters
    ----------
    kx_per_angstrom, ky_per_angstrom : frequency coordinates in 1/Å, any common shape ``G``.
    ctf : parameters of ``N`` particles.

    Returns
    -------
    ``(N, *G)`` float64 CTF values.
    """
    def per_particle(a: np.ndarray) -> np.ndarray:
        return np.asarray(a, dtype=np.float64).reshape((-1,) + (1,) * np.ndim(kx_per_angstrom))

    lam = per_particle(electron_wavelength_angstrom(ctf.voltage_kv))
    cs = per_particle(ctf.cs_mm) * 1e7
    q0 = per_particle(ctf.amplitude_contrast)
    u, v = per_particle(ctf.defocus_u_angstrom), per_particle(ctf.defocus_v_angstrom)
    azimuth = np.deg2rad(per_particle(ctf.defocus_angle_deg))
    k2 = kx_per_angstrom ** 2 + ky_per_angstrom ** 2
    theta = np.arctan2(ky_per_angstrom, kx_per_angstrom)
    defocus = 0.5 * (u + v) + 0.5 * (u - v) * np.cos(2.0 * (theta - azimuth))
    gamma = (-np.pi * lam * defocus * k2 + 0.5 * np.pi * cs * lam ** 3 * k2 ** 2
             - np.deg2rad(per_particle(ctf.phase_shift_deg))
             - np.arctan(q0 / np.sqrt(1.0 - q0 ** 2)))
    envelope = per_particle(ctf.scale) * np.exp(-per_particle(ctf.bfactor_angstrom2) * k2 / 4.0)
    return -envelope * np.sin(gamma)


def ctf_2d(ctf: CTFParams, box_size: int, pixel_size_angstrom: float) -> np.ndarray:
    """CTFs on the rfft grid of ``D x D`` images: ``(N, D, D//2 + 1)`` float32."""
    ky, kx = rfft_frequencies((box_size, box_size))
    return ctf_values(kx / pixel_size_angstrom, ky / pixel_size_angstrom, ctf).astype(np.float32)
