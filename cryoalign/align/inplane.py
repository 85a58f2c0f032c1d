"""In-plane rotations of 2D images, in real space and in Fourier space.

Convention (RELION's, :mod:`cryoalign.geometry.rotations` with rot = tilt = 0): a particle
seen at in-plane angle ``psi`` is ``particle(r) = reference(Rz(psi) r)``, ``Rz(psi)`` the
counter-clockwise rotation by ``psi`` of ``(x, y)`` about the box centre ``D//2``; in
Fourier space ``P(k) = Ref(Rz(psi) k)``. :func:`rotated_spectra` gives a reference's
spectrum as a particle at ``psi`` shows it; :func:`rotate_images` turns images by ``psi``
(``out(u) = in(Rz(psi)^T u)``), which brings a particle at ``psi`` back to the reference's
frame. The two agree: ``rotated_spectra(img, psi)`` is the spectrum of
``rotate_images(img, -psi)`` (up to the bilinear interpolation of the latter).
"""

from __future__ import annotations

import numba
import numpy as np

#: Zero-padding of the references' spectra that :func:`rotated_spectra` interpolates.
PAD = 2


@numba.njit(parallel=True, fastmath=True, cache=True)
def _sample_rotated(grids, cos_a, sin_a, qx, qy, out):
    """Bilinear reads of centred spectra ``grids`` ``(K, n, n)`` at ``Rz(psi_r) q_p`` (in
    grid units), zero outside."""
    k, n, _ = grids.shape
    c = n // 2
    for i in numba.prange(k):
        for r in range(len(cos_a)):
            ca, sa = cos_a[r], sin_a[r]
            for p in range(len(qx)):
                x = ca * qx[p] - sa * qy[p] + c
                y = sa * qx[p] + ca * qy[p] + c
                x0, y0 = int(np.floor(x)), int(np.floor(y))
                if x0 < 0 or y0 < 0 or x0 >= n - 1 or y0 >= n - 1:
                    out[i, r, p] = 0
                    continue
                fx, fy = x - x0, y - y0
                g = grids[i]
                top = g[y0, x0] * (1 - fx) + g[y0, x0 + 1] * fx
                bottom = g[y0 + 1, x0] * (1 - fx) + g[y0 + 1, x0 + 1] * fx
                out[i, r, p] = top * (1 - fy) + bottom * fy


def rotated_spectra(images: np.ndarray, angles_deg: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The centred spectra of real images ``(K, D, D)`` at the points ``(P, 2)`` ``(kx, ky)``
    (cycles per pixel) turned by each angle: ``out[k, r, p] = F_k(Rz(psi_r) q_p)``,
    ``(K, R, P)`` complex64, with ``F(q) = sum_u img(u) exp(-2 pi i q . (u - D//2))`` (the
    spectrum :func:`~cryoalign.fourier.transforms.rfft_centered` samples on its grid).

    As the 3D projector (:mod:`cryoalign.fourier.slicing`): each image is divided by the
    bilinear gridding kernel ``sinc^2``, zero-padded ``PAD`` times, transformed once and
    read by bilinear interpolation."""
    images = np.asarray(images, np.float64)
    k, d = images.shape[0], images.shape[-1]
    n = PAD * d
    x = np.arange(d) - d // 2
    kernel = np.sinc(x / n) ** 2
    padded = np.zeros((k, n, n))
    lo = n // 2 - d // 2
    padded[:, lo:lo + d, lo:lo + d] = images / (kernel[:, None] * kernel[None, :])
    grids = np.fft.fftshift(np.fft.fft2(np.fft.ifftshift(padded, axes=(1, 2))), axes=(1, 2))
    a = np.deg2rad(np.asarray(angles_deg, np.float64))
    pts = np.asarray(points, np.float64)
    out = np.empty((k, len(a), len(pts)), np.complex64)
    _sample_rotated(grids.astype(np.complex64), np.cos(a), np.sin(a), pts[:, 0] * n, pts[:, 1] * n, out)
    return out


@numba.njit(parallel=True, fastmath=True, cache=True)
def _rotate(images, cos_a, sin_a, out):
    n, d, _ = images.shape
    c0 = d // 2
    for i in numba.prange(n):
        ca, sa = cos_a[i], sin_a[i]
        for y in range(d):
            for x in range(d):
                u, v = x - c0, y - c0
                sx = ca * u + sa * v + c0                 # Rz(psi)^T (u, v)
                sy = -sa * u + ca * v + c0
                x0, y0 = int(np.floor(sx)), int(np.floor(sy))
                fx, fy = sx - x0, sy - y0
                acc = 0.0
                for dy in range(2):
                    yy = y0 + dy
                    if yy < 0 or yy >= d:
                        continue
                    wy = fy if dy else 1.0 - fy
                    for dx in range(2):
                        xx = x0 + dx
                        if 0 <= xx < d:
                            acc += wy * (fx if dx else 1.0 - fx) * images[i, yy, xx]
                out[i, y, x] = acc


def rotate_images(images: np.ndarray, angles_deg: np.ndarray) -> np.ndarray:
    """Images ``(N, D, D)`` turned counter-clockwise by ``angles_deg`` ``(N,)`` about
    ``D//2`` (bilinear; zero outside the box): ``out(u) = in(Rz(psi)^T u)``, float32."""
    images = np.ascontiguousarray(images, np.float32)
    a = np.deg2rad(np.asarray(angles_deg, np.float64))
    out = np.empty_like(images)
    _rotate(images, np.cos(a), np.sin(a), out)
    return out
