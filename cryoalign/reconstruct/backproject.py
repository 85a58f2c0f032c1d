"""Fourier insertion (backprojection) into a padded, Hermitian half-grid accumulator.

Each particle spectrum ``X`` (re-centred by its origin) is inserted at the map-frame
frequencies ``A^T k`` with the transpose of trilinear interpolation, as CTF-weighted data
``c X`` and weight ``c^2`` (RELION's ``BackProjector``). The accumulator keeps only
``k_x >= 0`` of a ``pad``-times oversampled grid: a point with ``k_x < 0`` is inserted as
its conjugate at ``-k``. The map is ``data / (weight + regulariser)`` per voxel, where the
regulariser is a per-shell Wiener term from a spectral SNR (``mean shell weight / SSNR``)
or, without one, a floor of ``1e-3`` of the shell's mean weight (RELION's ``skip_gridding``
path), followed by the inverse FFT, cropping, the ``sinc^2`` gridding correction and a
soft mask at radius ``D/2`` (the unmeasured corners are zeroed, as RELION does).

Shapes: accumulators ``(n, n, n//2 + 1)``, axis order ``[z, y, x]``; ``z``, ``y`` in
``fftshift`` order (zero at ``n//2``). The grid is the central block of the padded
``Dp = pad D`` grid (voxel spacing ``1/Dp`` cycles per pixel) that holds the frequencies
inserted: ``n = Dp`` up to Nyquist, less for a reconstruction to a lower ``max_frequency``
(RELION's ``current_size``), whose cost and memory then follow the resolution rather than
the box (:func:`~cryoalign.fourier.cropped.cropped_grid_size`). Insertion threads each
own a slab of ``z`` planes and add every particle's share to it in particle order, so
there is one grid per half set whatever the thread count, and the sums do not depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from cryoalign.fourier.cropped import central_inverse, cropped_grid_size
from cryoalign.fourier.filters import soft_sphere_mask
from cryoalign.fourier.frequencies import hermitian_weights
from cryoalign.fourier.phasors import phasors
from cryoalign.fourier.slicing import (
    PaddedTransform,
    central_section_points,
    gridding_correction,
    sample_rotated,
    volume_points,
)


@dataclass
class Accumulator:
    """Running sums of one reconstruction (one half set): CTF-weighted data and weights,
    filled by ``threads`` insertion threads (one slab of ``z`` planes each)."""

    data: np.ndarray
    weight: np.ndarray
    box_size: int
    pad: int
    threads: int = 1

    @staticmethod
    def empty(box_size: int, pad: int = 2, threads: int = 1, max_frequency: float = 0.5) -> "Accumulator":
        """Zeroed accumulators for a ``box_size`` map on the padded grid's block that holds
        frequencies up to ``max_frequency`` (cycles per pixel), filled by ``threads``."""
        n = cropped_grid_size(box_size, pad, max_frequency)
        shape = (n, n, n // 2 + 1)
        return Accumulator(np.zeros(shape, np.complex128), np.zeros(shape, np.float64),
                           box_size, pad, max(1, threads))

    @property
    def max_frequency(self) -> float:
        """The highest frequency (cycles per pixel) the grid holds with its interpolation
        neighbours: Nyquist (0.5) on the whole padded grid."""
        n, dp = self.data.shape[0], self.pad * self.box_size
        return 0.5 if n >= dp else (n - 4) / (2 * dp)

    def hermitian_plane(self) -> tuple[np.ndarray, np.ndarray]:
        """The ``k_x = 0`` plane of data and weight ``(n, n)`` made Hermitian: each of its
        points holds the sum of what went in at ``k`` and, conjugated, at ``-k``."""
        data, weight = self.data[..., 0], self.weight[..., 0]
        return data + np.conj(_at_minus_k(data)), weight + _at_minus_k(weight)

    def summed(self) -> tuple[np.ndarray, np.ndarray]:
        """Data and weight (new arrays) with the :meth:`hermitian_plane` in place."""
        data, weight = self.data.copy(), self.weight.copy()
        data[..., 0], weight[..., 0] = self.hermitian_plane()
        return data, weight

    def summed_weight(self) -> np.ndarray:
        """The weight of :meth:`summed` alone (a new array; the data are not copied)."""
        weight = self.weight.copy()
        weight[..., 0] += _at_minus_k(self.weight[..., 0])
        return weight


def _at_minus_k(plane: np.ndarray) -> np.ndarray:
    """A centred ``(n, n)`` plane (zero at ``n//2``, ``n`` even) read at ``-k``: reversing
    maps index ``i`` to ``n-1-i``, and the roll by 1 makes it ``n-i``."""
    return np.roll(plane[::-1, ::-1], 1, axis=(0, 1))


@numba.njit(parallel=True, cache=True)
def _insert(data, weight, rot, points, values, weights, r2_max, n_slabs):
    """Scatter ``values[n, p]`` (and ``weights[n, p]``) at ``rot[n].T @ points[p]``; thread
    ``t`` of ``n_slabs`` writes the ``z`` planes of its slab only."""
    n, _, nh = data.shape
    c = n // 2
    n_particles = rot.shape[0]
    for t in numba.prange(n_slabs):
        z_lo = t * n // n_slabs
        z_hi = (t + 1) * n // n_slabs
        for m in range(n_particles):
            a = rot[m]
            for p in range(points.shape[0]):
                px, py, pz = points[p, 0], points[p, 1], points[p, 2]
                if px * px + py * py + pz * pz > r2_max:
                    continue
                x = a[0, 0] * px + a[1, 0] * py + a[2, 0] * pz
                flip = x < 0
                z = a[0, 2] * px + a[1, 2] * py + a[2, 2] * pz
                if flip:
                    z = -z
                z += c
                z0 = int(np.floor(z))
                if z0 + 1 < z_lo or z0 >= z_hi:
                    continue
                y = a[0, 1] * px + a[1, 1] * py + a[2, 1] * pz
                v = values[m, p]
                w = weights[m, p]
                if flip:
                    x, y = -x, -y
                    v = np.conj(v)
                y += c
                y0 = int(np.floor(y))
                x0 = int(np.floor(x))
                fx = x - x0
                fy = y - y0
                fz = z - z0
                for dz in range(2):
                    zi = z0 + dz
                    if zi < z_lo or zi >= z_hi:
                        continue
                    wz = fz if dz else 1.0 - fz
                    for dy in range(2):
                        yi = y0 + dy
                        if yi < 0 or yi >= n:
                            continue
                        wy = fy if dy else 1.0 - fy
                        for dx in range(2):
                            xi = x0 + dx
                            if xi >= nh:
                                continue
                            f = wz * wy * (fx if dx else 1.0 - fx)
                            data[zi, yi, xi] += v * f
                            weight[zi, yi, xi] += w * f


def insert_spectra(acc: Accumulator, rotations: np.ndarray, frequencies_xyz: np.ndarray,
                   data: np.ndarray, weights: np.ndarray, r_max: float = 0.5,
                   kernel: str = "numpy") -> None:
    """Insert particle-frame coefficients into ``acc`` (in place).

    Parameters
    ----------
    rotations : ``(N, 3, 3)`` poses ``A`` (map to particle).
    frequencies_xyz : ``(P, 3)`` particle-frame frequencies in cycles per pixel of the
        unpadded box (half-spectrum points only; see :func:`slice_insertion_weights`).
    data : ``(N, P)`` complex, already CTF-weighted (``c X``) and re-centred.
    weights : ``(N, P)`` real (``c^2``, times any Hermitian multiplicity factor).
    r_max : coefficients beyond this radius (cycles per pixel), or beyond the
        accumulator's :attr:`~Accumulator.max_frequency`, are skipped.
    kernel : ``"numpy"`` (the numba kernel) or ``"jax"`` (on JAX's device,
        :func:`cryoalign.reconstruct.jax_insertion.insert_spectra_jax`).
    """
    scale = acc.pad * acc.box_size
    r_max = min(r_max, acc.max_frequency)
    rotations = np.ascontiguousarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    points = np.ascontiguousarray(frequencies_xyz * scale, dtype=np.float64)
    r2_max = float((r_max * scale) ** 2)
    if kernel == "jax":
        from cryoalign.reconstruct.jax_insertion import insert_spectra_jax
        insert_spectra_jax(acc.data, acc.weight, rotations, points, np.asarray(data), np.asarray(weights),
                           r2_max)
        return
    if kernel != "numpy":
        raise ValueError(f"insertion kernel {kernel!r}: expected 'numpy' or 'jax'")
    _insert(acc.data, acc.weight, rotations, points, np.ascontiguousarray(data, dtype=np.complex64),
            np.ascontiguousarray(weights, dtype=np.float32), r2_max, min(acc.threads, acc.data.shape[0]))


def slice_multiplicity(box_size: int) -> np.ndarray:
    """``(D * (D//2 + 1),)`` factors for inserting a 2D rfft half-plane: 1/2 on the ``k_x = 0``
    and Nyquist columns (whose mirror points are in the half-plane too), 1 elsewhere."""
    return (hermitian_weights((box_size, box_size)) / 2.0).ravel()


@dataclass(frozen=True)
class CentralSection:
    """The coefficients of a ``D x D`` image's rfft half plane that are inserted: their flat
    indices ``(U,)`` within the radius ``r_max`` (cycles per pixel), frequencies ``(U, 3)``
    ``(kx, ky, 0)`` and Hermitian multiplicities ``(U,)`` (:func:`slice_multiplicity`)."""

    index: np.ndarray
    points: np.ndarray
    multiplicity: np.ndarray
    r_max: float


@lru_cache(maxsize=8)
def central_section(box_size: int, r_max: float) -> CentralSection:
    """The :class:`CentralSection` of the coefficients with ``|k| <= r_max`` (cycles per
    pixel; cached, read-only arrays)."""
    points = central_section_points(box_size)
    index = np.flatnonzero(np.einsum("pi,pi->p", points, points) <= r_max ** 2)
    section = CentralSection(index, points[index], slice_multiplicity(box_size)[index], r_max)
    for a in (section.index, section.points, section.multiplicity):
        a.setflags(write=False)
    return section


def insert_sections(acc: Accumulator, rotations: np.ndarray, section: CentralSection,
                    coefficients: np.ndarray, ctf: np.ndarray | None,
                    particle_weights: np.ndarray | None = None,
                    origins_px: np.ndarray | None = None, kernel: str = "numpy",
                    data_ctf: np.ndarray | None = None) -> None:
    """Insert images given by their coefficients on ``section`` ``(N, U)`` complex, with
    CTFs there ``(N, U)`` (``None``: no CTF) at poses ``(N, 3, 3)``: the data times the CTF,
    the weight its square. ``data_ctf`` ``(N, U)``, when given, multiplies the data in
    place of the CTF (``|c|`` for phase-flipped images, 1 for CTF-premultiplied ones:
    :func:`~cryoalign.optics.ctf.insertion_ctf`). ``particle_weights``
    ``(N,)`` scale each image's data and weight (default 1); ``origins_px`` ``(N, 2)``
    translate each image back by its RELION origin first (the particle is the projection
    translated by minus the origin), on these coefficients only."""
    mult = section.multiplicity[None]
    if particle_weights is not None:
        mult = mult * np.asarray(particle_weights, dtype=np.float64)[:, None]
    data = coefficients
    if origins_px is not None:
        data = data * phasors(np.asarray(origins_px, dtype=np.float64) @ section.points[:, :2].T)
    if ctf is None:
        weights = np.broadcast_to(mult, data.shape)
    else:
        data, weights = data * (ctf if data_ctf is None else data_ctf), ctf * ctf * mult
    insert_spectra(acc, rotations, section.points, data * mult, weights, section.r_max, kernel)


def insert_images(acc: Accumulator, rotations: np.ndarray, spectra: np.ndarray,
                  ctf: np.ndarray | None, r_max: float = 0.5,
                  particle_weights: np.ndarray | None = None, kernel: str = "numpy") -> None:
    """Insert re-centred 2D rfft spectra ``(N, D, D//2 + 1)`` with CTFs ``(N, D, D//2 + 1)``
    (``None``: no CTF) as central sections; ``particle_weights`` ``(N,)`` scale each
    particle's data and weight (posterior weights of a pose; default 1). Only the
    coefficients within ``r_max`` and the grid's reach go to the insertion ``kernel``
    (:func:`insert_sections`)."""
    section = central_section(acc.box_size, min(r_max, acc.max_frequency))
    n = len(spectra)
    insert_sections(acc, rotations, section, spectra.reshape(n, -1)[:, section.index],
                    None if ctf is None else ctf.reshape(n, -1)[:, section.index], particle_weights,
                    kernel=kernel)


@lru_cache(maxsize=8)
def shell_of_padded_grid(box_size: int, pad: int, size: int) -> np.ndarray:
    """Unpadded Fourier shell ``round(|k| D)`` of every voxel of the padded half grid's
    central block of ``size`` (``pad D``: all of it), ``(n, n, n//2+1)`` int32 (read-only,
    cached)."""
    n = size
    k2 = ((np.arange(n) - n // 2) ** 2).astype(np.float32)
    kx2 = (np.arange(n // 2 + 1) ** 2).astype(np.float32)
    r = np.sqrt(k2[:, None, None] + k2[None, :, None] + kx2[None, None, :]) / pad
    shells = np.rint(r).astype(np.int32)
    shells.setflags(write=False)
    return shells


@lru_cache(maxsize=8)
def _shell_counts(box_size: int, pad: int, size: int) -> np.ndarray:
    """Voxels of the padded half grid of ``size`` in each shell of :func:`shell_of_padded_grid`,
    ``(D//2 + 1,)`` (the shells to Nyquist)."""
    return np.bincount(shell_of_padded_grid(box_size, pad, size).ravel(), minlength=box_size // 2 + 1
                       )[:box_size // 2 + 1]


@lru_cache(maxsize=4)
def _real_space_correction(box_size: int, pad: int) -> np.ndarray:
    """The soft sphere of radius ``D/2`` (3-px cosine edge) over the ``sinc^2`` gridding
    correction, ``(D, D, D)`` (read-only, cached)."""
    factor = soft_sphere_mask(box_size, box_size / 2, 3.0) / gridding_correction(box_size, pad)
    factor.setflags(write=False)
    return factor


@numba.njit(parallel=True, cache=True)
def _regularised_quotient(data, weight, plane_data, plane_weight, shells, reg_shell, max_shell,
                          min_weight, out):
    """``out = data / (weight + reg_shell[shell])`` where ``shell <= max_shell`` and the
    weight exceeds ``min_weight``, 0 elsewhere; the ``k_x = 0`` plane read from
    ``plane_data`` / ``plane_weight``."""
    n = data.shape[0]
    for z in numba.prange(n):
        for y in range(n):
            for x in range(data.shape[2]):
                s = shells[z, y, x]
                if x == 0:
                    d, w = plane_data[z, y], plane_weight[z, y]
                else:
                    d, w = data[z, y, x], weight[z, y, x]
                if s <= max_shell and w > min_weight:
                    out[z, y, x] = d / (w + reg_shell[s])
                else:
                    out[z, y, x] = 0.0


def reconstruct_map(acc: Accumulator, ssnr: np.ndarray | None = None,
                    weight_floor: float = 1e-3, r_max: float = 0.5) -> np.ndarray:
    """The real-space map ``(D, D, D)`` float32 from an accumulator.

    ``ssnr`` : per-shell spectral SNR ``(D//2 + 1,)`` for a Wiener filter (e.g.
    ``FSC / (1 - FSC)`` from half maps); ``None`` divides by the weights with only the
    ``weight_floor`` (fraction of each shell's mean weight) as regulariser. Shells beyond
    ``r_max`` or the grid's :attr:`~Accumulator.max_frequency` (cycles per pixel) are zero.
    """
    d, pad = acc.box_size, acc.pad
    plane_data, plane_weight = acc.hermitian_plane()
    size = acc.data.shape[0]
    shells = shell_of_padded_grid(d, pad, size)
    n_shells = d // 2 + 1
    counts = _shell_counts(d, pad, size)
    # shell sums of the weights, with the k_x = 0 plane's Hermitian sums in place of its own
    shell_weight = (np.bincount(shells.ravel(), acc.weight.ravel(), minlength=n_shells)[:n_shells]
                    + np.bincount(shells[..., 0].ravel(), (plane_weight - acc.weight[..., 0]).ravel(),
                                  minlength=n_shells)[:n_shells])
    mean_w = shell_weight / np.maximum(counts, 1)
    reg_shell = weight_floor * mean_w
    if ssnr is not None:
        ssnr = np.clip(np.asarray(ssnr, dtype=np.float64)[:n_shells], 1e-6, None)
        reg_shell = np.maximum(reg_shell, mean_w / ssnr)
    spectrum = np.empty(acc.data.shape, np.complex64)
    # shells past the grid's max_frequency are incomplete (in a cropped grid's corners): left out
    max_shell = min(n_shells - 1, int(np.floor(min(r_max, acc.max_frequency) * d)))
    # weights at rounding level (e.g. left by the symmetrisation's resampling) are no measurement
    min_weight = 1e-12 * max(float(mean_w.max()), 0.0)
    _regularised_quotient(acc.data, acc.weight, plane_data, plane_weight, shells, reg_shell, max_shell,
                          min_weight, spectrum)
    # the central D^3 of the padded box's inverse (its centre at the padded origin);
    # outside radius D/2 nothing was measured (the corners of the particle boxes): zero it
    # with a 3-px cosine edge, as RELION does to its reconstructions
    volume = central_inverse(spectrum, pad, d)
    return volume * _real_space_correction(d, pad).astype(np.float32)


def insert_volumes(acc: Accumulator, rotations: np.ndarray, spectra: np.ndarray,
                   weights: np.ndarray, r_max: float = 0.5) -> None:
    """Insert 3D particles (subtomograms) with their Fourier weights.

    ``spectra`` are ``(N, Dp, Dp, Dp//2 + 1)`` rfft spectra of the particles zero-padded to
    the accumulator's ``Dp = pad * D`` box (centre kept at the box centre), already
    multiplied by their weight ``W`` (wedge or 3D CTF) and re-centred; ``weights`` are
    ``W^2`` on the same grid. Data are inserted rotated back into the map frame.
    """
    dp = acc.pad * acc.box_size
    points = volume_points(dp)                 # cycles per pixel on the padded grid
    mult = (hermitian_weights((dp, dp, dp)) / 2.0).ravel()[None]
    n = len(spectra)
    insert_spectra(acc, rotations, points, spectra.reshape(n, -1) * mult,
                   weights.reshape(n, -1) * mult, r_max)


def on_grid(acc: Accumulator, size: int) -> Accumulator:
    """``acc`` on the padded grid's central block of ``size`` (at least its own, even): the
    same sums, zero in the added border (e.g. to add an accumulator of a lower resolution)."""
    n = acc.data.shape[0]
    if size == n:
        return acc
    if size < n or size % 2 or size > acc.pad * acc.box_size:
        raise ValueError(f"grid size {size}: expected an even size from {n} to {acc.pad * acc.box_size}")
    lo = size // 2 - n // 2
    block = (slice(lo, lo + n), slice(lo, lo + n), slice(0, n // 2 + 1))
    data = np.zeros((size, size, size // 2 + 1), acc.data.dtype)
    weight = np.zeros(data.shape, acc.weight.dtype)
    data[block], weight[block] = acc.data, acc.weight
    return Accumulator(data, weight, acc.box_size, acc.pad, acc.threads)


def combine(a: Accumulator, b: Accumulator) -> Accumulator:
    """The accumulator of both sets (e.g. the two half sets for the final map)."""
    return Accumulator(a.data + b.data, a.weight + b.weight, a.box_size, a.pad, a.threads)


def symmetrised(acc: Accumulator, operators: np.ndarray) -> Accumulator:
    """The accumulator of a symmetric map: data and weight summed over the group,
    ``D_sym(k) = sum_S D(S^T k)`` (``operators`` ``(|G|, 3, 3)``, the identity included), as
    RELION's ``BackProjector::symmetrise`` does before its reconstruction.

    Each image counts once for each symmetry mate ``A @ S`` of its pose, up to one trilinear
    resampling of the accumulated grid. The result's ``k_x = 0`` plane holds half the
    (Hermitian) sums, so that :meth:`Accumulator.summed` folds it back to the whole; the
    identity alone returns ``acc`` itself.
    """
    operators = np.asarray(operators, np.float64).reshape(-1, 3, 3)
    if len(operators) == 1 and np.array_equal(operators[0], np.eye(3)):
        return acc
    data, weight = acc.summed()
    n, dp = data.shape[0], acc.pad * acc.box_size
    full_data = PaddedTransform(_hermitian_full_grid(data), acc.box_size, acc.pad)
    full_weight = PaddedTransform(_hermitian_full_grid(weight.astype(np.complex128)), acc.box_size, acc.pad)
    kz, ky, kx = np.meshgrid(np.arange(n) - n // 2, np.arange(n) - n // 2, np.arange(n // 2 + 1),
                             indexing="ij")
    points = np.stack([kx.ravel(), ky.ravel(), kz.ravel()], axis=1) / dp   # cycles per unpadded pixel
    sym_data = np.zeros(data.shape, np.complex128)
    sym_weight = np.zeros(weight.shape, np.float64)
    for operator in operators:
        sym_data += sample_rotated(full_data, operator[None], points)[0].reshape(data.shape)
        sym_weight += sample_rotated(full_weight, operator[None], points)[0].real.reshape(weight.shape)
    sym_data[..., 0] *= 0.5
    sym_weight[..., 0] *= 0.5
    return Accumulator(sym_data, sym_weight, acc.box_size, acc.pad, acc.threads)


def _hermitian_full_grid(half: np.ndarray) -> np.ndarray:
    """The full centred ``(Dp, Dp, Dp)`` complex64 grid of a half grid ``(Dp, Dp, Dp//2 + 1)``
    (``k_x >= 0``; ``z``, ``y`` in ``fftshift`` order), completed by ``F(-k) = conj(F(k))``.
    The ``k_x = -Dp/2`` plane is left zero (beyond the Nyquist radius that is used)."""
    dp = half.shape[0]
    c = dp // 2
    full = np.zeros((dp, dp, dp), np.complex64)
    full[:, :, c:] = half[:, :, :c]
    mirrored = np.roll(half[::-1, ::-1, :], 1, axis=(0, 1))     # mirrored[z, y, j] = half[-z, -y, j]
    full[:, :, c - 1::-1] = np.conj(mirrored[:, :, 1:c + 1])
    return full
