"""RELION's contrast transfer function (``src/ctf.h``), positive at zero frequency.

``CTF(k) = -scale * exp(-B k^2 / 4) * sin(gamma)`` with
``gamma = -pi lambda df(theta) k^2 + (pi/2) Cs lambda^3 k^4 - phase_shift - atan(Q0/sqrt(1-Q0^2))``
and ``df(theta) = (U+V)/2 + (U-V)/2 cos 2(theta - defocus_angle)``, ``theta`` the angle of
``k`` from the x axis, ``k`` in 1/Å, defocus positive for underfocus. ASPIRE, cryoJAX and
cryoDRGN use the opposite overall sign.
"""

from __future__ import annotations

import numba
import numpy as np

from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.fourier.phasors import sine
from cryoalign.types import CTFParams


def electron_wavelength_angstrom(voltage_kv: np.ndarray | float) -> np.ndarray:
    """Relativistic electron wavelength in Å for an accelerating voltage in kV."""
    v = np.asarray(voltage_kv, dtype=np.float64) * 1e3
    return 12.2643247 / np.sqrt(v * (1.0 + v * 0.978466e-6))


@numba.njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _ctf_kernel(k2, cos2, sin2, mean_df, dev_cos, dev_sin, k1, k2_cs, offset, scale, b_quarter, out):
    """out[n, g] = -scale_n exp(-B_n k2_g / 4) sin(gamma_ng) (see the module docstring)."""
    for n in numba.prange(out.shape[0]):
        for g in range(out.shape[1]):
            q = k2[g]
            defocus = mean_df[n] + dev_cos[n] * cos2[g] + dev_sin[n] * sin2[g]
            gamma = -k1[n] * defocus * q + k2_cs[n] * q * q - offset[n]
            envelope = np.exp(-b_quarter[n] * q) if b_quarter[n] != 0.0 else 1.0
            out[n, g] = -scale[n] * envelope * sine(gamma)


def ctf_values(kx_per_angstrom: np.ndarray, ky_per_angstrom: np.ndarray,
               ctf: CTFParams, dtype: type = np.float64) -> np.ndarray:
    """CTF of each particle at the given frequencies.

    Parameters
    ----------
    kx_per_angstrom, ky_per_angstrom : frequency coordinates in 1/Å, any common shape ``G``.
    ctf : parameters of ``N`` particles.

    Returns
    -------
    ``(N, *G)`` CTF values of ``dtype`` (computed in float64).
    """
    kx, ky = np.broadcast_arrays(np.asarray(kx_per_angstrom, dtype=np.float64),
                                 np.asarray(ky_per_angstrom, dtype=np.float64))
    grid_shape = kx.shape
    kx, ky = kx.ravel(), ky.ravel()
    theta = np.arctan2(ky, kx)             # cos 2(theta - az) = cos2t cos2az + sin2t sin2az

    def f64(a) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1))

    lam = electron_wavelength_angstrom(f64(ctf.voltage_kv))
    q0 = f64(ctf.amplitude_contrast)
    u, v = f64(ctf.defocus_u_angstrom), f64(ctf.defocus_v_angstrom)
    azimuth = np.deg2rad(f64(ctf.defocus_angle_deg))
    deviation = 0.5 * (u - v)
    out: np.ndarray = np.empty((len(u), kx.size), dtype=dtype)
    _ctf_kernel(kx * kx + ky * ky, np.cos(2.0 * theta), np.sin(2.0 * theta), 0.5 * (u + v),
                deviation * np.cos(2.0 * azimuth), deviation * np.sin(2.0 * azimuth),
                np.pi * lam, 0.5 * np.pi * f64(ctf.cs_mm) * 1e7 * lam ** 3,
                np.deg2rad(f64(ctf.phase_shift_deg)) + np.arctan(q0 / np.sqrt(1.0 - q0 ** 2)),
                f64(ctf.scale), f64(ctf.bfactor_angstrom2) / 4.0, out)
    return out.reshape((len(u),) + grid_shape)


def ctf_2d(ctf: CTFParams, box_size: int, pixel_size_angstrom: float,
           max_frequency: float = 1.0) -> np.ndarray:
    """CTFs on the rfft grid of ``D x D`` images: ``(N, D, D//2 + 1)`` float32, computed
    out to ``max_frequency`` (cycles per pixel; 0 beyond it, default: everywhere)."""
    ky, kx = rfft_frequencies((box_size, box_size))
    if max_frequency >= 1.0:                     # past the grid's corner (sqrt(2)/2)
        return ctf_values(kx / pixel_size_angstrom, ky / pixel_size_angstrom, ctf, np.float32)
    inside = kx ** 2 + ky ** 2 <= max_frequency ** 2
    out = np.zeros((len(ctf.defocus_u_angstrom),) + kx.shape, np.float32)
    out[:, inside] = ctf_values(kx[inside] / pixel_size_angstrom, ky[inside] / pixel_size_angstrom,
                                ctf, np.float32)
    return out


def _per_particle(flags: np.ndarray | None, ctf: np.ndarray) -> np.ndarray | None:
    """``(N,)`` flags shaped to broadcast over ``(N, ...)`` CTFs; ``None`` if none is set."""
    if flags is None or not np.any(flags):
        return None
    return np.asarray(flags, dtype=bool).reshape((-1,) + (1,) * (ctf.ndim - 1))


def measured_ctf(ctf: np.ndarray, phase_flipped: np.ndarray | None = None,
                 premultiplied: np.ndarray | None = None) -> np.ndarray:
    """The CTF that the images ``(N, ...)`` carry, what the score multiplies the reference
    by: ``c``; ``|c|`` for images phase-flipped (multiplied by sign(c)); ``c^2`` for images
    premultiplied by ``c`` (both flags: premultiplied). As RELION's E-step
    (``ml_optimiser.cpp``: ``getFftwImage(..., ctf_phase_flipped, ...)``, squared when
    ``ctf_premultiplied``). ``phase_flipped``, ``premultiplied``: ``(N,)`` bool or ``None``."""
    flipped, pre = _per_particle(phase_flipped, ctf), _per_particle(premultiplied, ctf)
    out = ctf
    if flipped is not None:
        out = np.where(flipped, np.abs(ctf), out)
    if pre is not None:
        out = np.where(pre, ctf * ctf, out)
    return out.astype(ctf.dtype, copy=False)


def insertion_ctf(ctf: np.ndarray, phase_flipped: np.ndarray | None = None,
                  premultiplied: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(data factor, weight)`` of images ``(N, ...)`` in a reconstruction, as RELION's
    ``reconstructor.cpp`` / ``ml_optimiser.cpp`` insert them: the data times ``c`` (``|c|``
    for phase-flipped images, 1 for premultiplied ones, which carry ``c`` already) and the
    weight ``c^2`` for all three, so that the division by the summed weights restores the
    map. ``phase_flipped``, ``premultiplied``: ``(N,)`` bool or ``None``."""
    flipped, pre = _per_particle(phase_flipped, ctf), _per_particle(premultiplied, ctf)
    data = ctf
    if flipped is not None:
        data = np.where(flipped, np.abs(ctf), data)
    if pre is not None:
        data = np.where(pre, np.ones_like(ctf), data)
    return data.astype(ctf.dtype, copy=False), ctf * ctf
