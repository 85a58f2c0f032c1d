"""Missing-wedge masks and tilt-sampled 3D CTFs of subtomograms.

For a tilt about the axis ``a = (-sin alpha, cos alpha, 0)`` (``alpha`` =
``TiltGeometry.axis_angle_deg``; ``alpha = 0`` is the y axis), the image at tilt ``theta``
measures the central plane spanned by ``a`` and ``u_theta = R_a(theta) x``-hat, whose
normal is ``n_theta = R_a(theta) z``-hat, ``(sin theta, 0, cos theta)`` for the y axis. A
frequency ``k`` lies in the plane of tilt ``theta(k) = atan2(-k.w, k.u0)`` folded into
``(-90, 90]`` where ``u0`` is the in-plane axis normal to ``a`` and ``w = z``. It is
measured when ``min_tilt <= theta(k) <= max_tilt``; frequencies on the tilt axis are
measured by every tilt.

Functions take frequency arrays (cycles per pixel, array-axis order ``(kz, ky, kx)``), so
the same code fills rfft grids (for computation) and full ``fftshift``-ed boxes (for the
``rlnCtfImage`` files RELION reads).
"""

from __future__ import annotations

import numpy as np

from cryoalign.optics.ctf import ctf_values
from cryoalign.types import CTFParams, ParticleSet, TiltGeometry


def _tilt_frame(frequencies: tuple[np.ndarray, np.ndarray, np.ndarray], tilt: TiltGeometry):
    """Components of ``k`` along the in-plane normal to the axis, the axis, and z."""
    kz, ky, kx = frequencies
    alpha = np.deg2rad(tilt.axis_angle_deg)
    along_axis = -np.sin(alpha) * kx + np.cos(alpha) * ky
    across_axis = np.cos(alpha) * kx + np.sin(alpha) * ky
    return across_axis, along_axis, kz


def tilt_of_frequency_deg(frequencies: tuple[np.ndarray, np.ndarray, np.ndarray],
                          tilt: TiltGeometry) -> np.ndarray:
    """The tilt angle (degrees, in ``(-90, 90]``) whose measured plane contains each ``k``."""
    u, _, w = _tilt_frame(frequencies, tilt)
    theta = np.rad2deg(np.arctan2(-w, u))
    return np.where(theta > 90.0, theta - 180.0, np.where(theta <= -90.0, theta + 180.0, theta))


def wedge_mask(frequencies: tuple[np.ndarray, np.ndarray, np.ndarray],
               tilt: TiltGeometry) -> np.ndarray:
    """Binary Fourier coverage (1 measured, 0 missing) of a tilt series, float32."""
    u, _, w = _tilt_frame(frequencies, tilt)
    theta = tilt_of_frequency_deg(frequencies, tilt)
    on_axis = (np.abs(u) < 1e-12) & (np.abs(w) < 1e-12)
    inside = (theta >= tilt.min_tilt_deg - 1e-9) & (theta <= tilt.max_tilt_deg + 1e-9)
    return (inside | on_axis).astype(np.float32)


def ctf_3d(frequencies: tuple[np.ndarray, np.ndarray, np.ndarray], tilt: TiltGeometry,
           ctf: CTFParams, pixel_size_angstrom: float) -> np.ndarray:
    """Tilt-sampled 3D CTF of one particle: the CTF of the nearest sampled tilt, times the wedge.

    Each frequency inside the wedge takes the CTF value of the tilt image whose measured
    plane is nearest in angle (``tilt.step_deg`` sets the sampling; a continuous wedge
    uses the 0° image), evaluated at the frequency's in-plane coordinates in that image
    (across the axis, along the axis). ``ctf`` holds one particle; the defocus is the same
    for every tilt (no defocus gradient).
    """
    u, v, w = _tilt_frame(frequencies, tilt)
    angles = tilt.tilt_angles_deg()
    theta = tilt_of_frequency_deg(frequencies, tilt)
    nearest = angles[np.argmin(np.abs(theta[..., None] - angles), axis=-1)]
    t = np.deg2rad(nearest)
    in_plane_u = u * np.cos(t) - w * np.sin(t)          # k . R_a(theta) x-hat
    values = ctf_values(in_plane_u / pixel_size_angstrom, v / pixel_size_angstrom, ctf)[0]
    return (values * wedge_mask(frequencies, tilt)).astype(np.float32)


def fourier_weights(frequencies: tuple[np.ndarray, ...], particles: ParticleSet,
                    tilts: list[TiltGeometry], with_ctf: bool) -> np.ndarray:
    """Per-particle Fourier weights ``(N, *grid)``: wedge masks or tilt-sampled 3D CTFs."""
    kz, ky, kx = frequencies                        # a 3D grid
    grid = (kz, ky, kx)
    if with_ctf:
        return np.stack([ctf_3d(grid, tilt, particles.ctf.take(slice(i, i + 1)),
                                particles.pixel_size_angstrom)
                         for i, tilt in enumerate(tilts)])
    masks = {tilt: wedge_mask(grid, tilt) for tilt in set(tilts)}
    return np.stack([masks[tilt] for tilt in tilts])
