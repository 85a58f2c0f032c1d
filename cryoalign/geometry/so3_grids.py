"""Orientation grids on SO(3): RELION HEALPix grids, Hopf-fibration grids, local balls.

Rotations follow :mod:`cryoalign.geometry.rotations` (poses ``A`` map to particle,
RELION ZYZ Euler angles in degrees, scalar-first quaternions with ``w >= 0``).

* :func:`healpix_grid` is RELION's sampling: HEALPix ``Nside = 2**order`` directions in
  NESTED order (``theta -> tilt``, ``phi -> rot``) times ``6 * 2**order`` psi values
  ``0, step, 2 step, ...`` in ``[0, 360)``, step ``60 / 2**order`` degrees; direction-major
  (index = ``direction * n_psi + psi_index``).
* :func:`hopf_grid` is Yershova et al. (2010) / cryoDRGN ``so3_grid.grid_SO3``: the same
  HEALPix directions times the S^1 fibre ``psi = (j + 1/2) * 2 pi / (6 * 2**order)``;
  index = ``s2_index * n_psi + psi_index``, so that the 8 children of a cell at
  ``order + 1`` are the 4 NESTED HEALPix children times the 2 psi halves
  (:func:`hopf_children`).
"""

from __future__ import annotations

import numpy as np

from .rotations import (
    compose,
    euler_to_matrix,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_rotations,
    rotvec_to_matrix,
)

__all__ = [
    "healpix_grid",
    "hopf_grid",
    "hopf_children",
    "hopf_rotations",
    "covering_radius_deg",
    "local_grid",
    "orientation_grid",
]


def _check_order(order: int) -> int:
    if int(order) != order or order < 0:
        raise ValueError(f"grid order {order}: expected a non-negative integer")
    return int(order)


# -------------------------------------------------------------------- RELION HEALPix


def healpix_grid(order: int) -> tuple[np.ndarray, float]:
    """RELION's HEALPix orientation grid.

    Parameters
    ----------
    order : int
        HEALPix order (``Nside = 2**order``), RELION's ``healpix_order``.

    Returns
    -------
    euler_deg : ndarray, shape (72 * 8**order, 3)
        ``(rot, tilt, psi)`` degrees; ``rot = phi``, ``tilt = theta`` of the NESTED
        HEALPix pixel centres, ``psi`` in ``[0, 360)``; direction-major order.
    step_deg : float
        Angular step ``60 / 2**order`` degrees (``360 / n_psi``).
    """
    order = _check_order(order)
    nside = 2 ** order
    import healpy as hp  # imported on use: ~1 s to import
    theta, phi = hp.pix2ang(nside, np.arange(12 * nside * nside), nest=True)
    n_psi = 6 * nside
    step = 360.0 / n_psi
    psi = step * np.arange(n_psi)
    euler = np.empty((len(theta), n_psi, 3))
    euler[:, :, 0] = np.rad2deg(phi)[:, None]
    euler[:, :, 1] = np.rad2deg(theta)[:, None]
    euler[:, :, 2] = psi[None, :]
    return euler.reshape(-1, 3), float(step)


# ----------------------------------------------------------------------------- Hopf


def _hopf_quaternions(theta: np.ndarray, phi: np.ndarray, psi: np.ndarray) -> np.ndarray:
    ct, st = np.cos(0.5 * theta), np.sin(0.5 * theta)
    q = np.stack([ct * np.cos(0.5 * psi), ct * np.sin(0.5 * psi),
                  st * np.cos(phi + 0.5 * psi), st * np.sin(phi + 0.5 * psi)], axis=-1)
    w_sign = np.where(q[..., 0] < 0.0, -1.0, 1.0)
    return q * w_sign[..., None]


def _hopf_coordinates(order: int, indices) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    order = _check_order(order)
    nside = 2 ** order
    n_psi = 6 * nside
    idx = np.asarray(indices, dtype=np.int64)
    n_total = 12 * nside * nside * n_psi
    if idx.size and (idx.min() < 0 or idx.max() >= n_total):
        raise ValueError(f"Hopf indices out of range [0, {n_total}) for order {order}")
    s2, s1 = np.divmod(idx, n_psi)
    import healpy as hp
    theta, phi = hp.pix2ang(nside, s2, nest=True)
    psi = (s1 + 0.5) * (2.0 * np.pi / n_psi)
    return np.asarray(theta, float), np.asarray(phi, float), psi


def hopf_grid(order: int) -> np.ndarray:
    """Hopf-fibration grid of SO(3) (Yershova et al. 2010; cryoDRGN ``grid_SO3``).

    Parameters
    ----------
    order : int
        Resolution: ``12 * 4**order`` HEALPix directions times ``6 * 2**order`` psi.

    Returns
    -------
    quaternions : ndarray, shape (72 * 8**order, 4)
        Scalar-first unit quaternions (sign made ``w >= 0``) from Hopf coordinates
        ``(cos θ/2 cos ψ/2, cos θ/2 sin ψ/2, sin θ/2 cos(φ+ψ/2), sin θ/2 sin(φ+ψ/2))``;
        index ``s2_index * 6 * 2**order + psi_index``. Use :func:`hopf_rotations` for
        matrices.
    """
    order = _check_order(order)
    n = 72 * 8 ** order
    return _hopf_quaternions(*_hopf_coordinates(order, np.arange(n)))


def hopf_rotations(order: int, indices=None) -> np.ndarray:
    """Rotation matrices of Hopf grid points.

    Parameters
    ----------
    order : int
    indices : array_like of int, shape (n,), optional
        Grid indices at ``order`` (default: the whole grid).

    Returns
    -------
    A : ndarray, shape (n, 3, 3)
    """
    order = _check_order(order)
    if indices is None:
        indices = np.arange(72 * 8 ** order)
    return quaternion_to_matrix(_hopf_quaternions(*_hopf_coordinates(order, indices)))


def hopf_children(order: int, indices) -> np.ndarray:
    """The 8 sub-cells at ``order + 1`` of Hopf grid cells at ``order``.

    Parameters
    ----------
    order : int
        Order of the parent ``indices``.
    indices : array_like of int, shape (n,)

    Returns
    -------
    children : ndarray of int64, shape (n, 8)
        Indices at ``order + 1``: NESTED HEALPix children ``4 s2 + a`` (a = 0..3) times
        psi halves ``2 j + b`` (b = 0, 1), ordered ``a``-major. Together they are the
        whole grid at ``order + 1``, each index once.

    Notes
    -----
    Children lie inside the parent's coordinate cell (HEALPix pixel x psi interval).
    In SO(3) they are within ~0.7 step of the parent in the northern hemisphere,
    but the Hopf section twists towards ``theta = pi`` (the rotation depends on
    ``phi + psi/2`` there), so southern cells are elongated and a child can be up to
    ~55 degrees from its parent at any order (as in cryoDRGN). Hierarchical searches
    should keep several candidates per level.
    """
    order = _check_order(order)
    n_psi = 6 * 2 ** order
    idx = np.asarray(indices, dtype=np.int64)
    n_total = 72 * 8 ** order
    if idx.size and (idx.min() < 0 or idx.max() >= n_total):
        raise ValueError(f"Hopf indices out of range [0, {n_total}) for order {order}")
    s2, s1 = np.divmod(idx.reshape(-1), n_psi)
    s2c = 4 * s2[:, None, None] + np.arange(4)[None, :, None]
    s1c = 2 * s1[:, None, None] + np.arange(2)[None, None, :]
    return (s2c * (2 * n_psi) + s1c).reshape(-1, 8)


# ------------------------------------------------------------------ covering radius


def covering_radius_deg(grid_rotations, n_probe: int, rng: np.random.Generator,
                        chunk_elements: int = 2 ** 18) -> tuple[float, float, float]:
    """Measured covering radius of a rotation grid.

    For ``n_probe`` uniform random rotations, the geodesic distance to the nearest grid
    rotation, ``2 arccos(max_g |q_probe . q_g|)``, computed in chunks.

    Parameters
    ----------
    grid_rotations : array_like, shape (M, 3, 3)
    n_probe : int
        Number of uniform random probe rotations.
    rng : numpy.random.Generator
    chunk_elements : int
        Probe-grid dot products computed at once (memory bound).

    Returns
    -------
    max_deg, mean_deg, p99_deg : float
        Maximum (the covering-radius estimate; a lower bound of the true radius), mean
        and 99th percentile of the nearest-grid-point distance, degrees.
    """
    Qg = matrix_to_quaternion(np.asarray(grid_rotations, dtype=np.float64))
    Qg = Qg.reshape(-1, 4)
    Qp = matrix_to_quaternion(random_rotations(n_probe, rng))
    QgT = np.ascontiguousarray(Qg.T)
    chunk = max(1, int(chunk_elements) // max(1, len(Qg)))
    best = np.empty(len(Qp))
    for start in range(0, len(Qp), chunk):
        dots = Qp[start:start + chunk] @ QgT
        best[start:start + chunk] = np.maximum(dots.max(axis=1), -dots.min(axis=1))
    dist = np.rad2deg(2.0 * np.arccos(np.clip(best, 0.0, 1.0)))
    return float(dist.max()), float(dist.mean()), float(np.percentile(dist, 99))


# ----------------------------------------------------------------------- local grids


def local_grid(center, half_width_deg: float, step_deg: float) -> np.ndarray:
    """Rotations in a geodesic ball around ``center``.

    ``center @ rotvec_to_matrix(v)`` for ``v`` on the cubic lattice ``step * Z^3``
    (radians from degrees) with ``|v| <= half_width``; the small rotation acts first
    (in the map frame), so every point lies at geodesic distance ``|v|`` from
    ``center``. ``v = 0`` (the centre itself) is always first.

    Parameters
    ----------
    center : array_like, shape (3, 3)
    half_width_deg : float
        Ball radius, degrees, in ``[0, 180]``.
    step_deg : float
        Lattice spacing, degrees, > 0.

    Returns
    -------
    rotations : ndarray, shape (K, 3, 3)
        ``K ≈ (4/3) pi (half_width / step)^3`` for ``half_width >> step``.
    """
    C = np.asarray(center, dtype=np.float64)
    if C.shape != (3, 3):
        raise ValueError(f"expected a (3, 3) center, got {C.shape}")
    if not step_deg > 0:
        raise ValueError(f"step {step_deg} deg: expected > 0")
    if not 0 <= half_width_deg <= 180:
        raise ValueError(f"half width {half_width_deg} deg: expected in [0, 180]")
    v = np.deg2rad(step_deg) * cubic_ball(half_width_deg / step_deg).astype(np.float64)
    return compose(C, rotvec_to_matrix(v))


def cubic_ball(radius_steps: float) -> np.ndarray:
    """The integer points ``m`` ``(K, 3)`` with ``|m| <= radius_steps``, the centre first,
    then by distance (ties in ``meshgrid`` order): the lattice of :func:`local_grid` in
    units of its step."""
    n = int(np.floor(radius_steps + 1e-9))
    k = np.arange(-n, n + 1)
    lattice = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    r2 = np.sum(lattice ** 2, axis=1)
    keep = r2 <= radius_steps ** 2 * (1 + 1e-12)
    lattice, r2 = lattice[keep], r2[keep]
    return lattice[np.argsort(r2, kind="stable")]


# -------------------------------------------------------------------- global grids


def orientation_grid(step_deg: float, max_order: int = 6) -> np.ndarray:
    """RELION HEALPix grid of the coarsest order whose step is at most ``step_deg``.

    Picks the smallest ``order`` with ``60 / 2**order <= step_deg`` (order 0 for any
    step >= 60) and returns its :func:`healpix_grid` as matrices.

    Parameters
    ----------
    step_deg : float
        Requested angular step, degrees, > 0.
    max_order : int
        Refuse (ValueError) orders above this (order 6 already has 18.9 M rotations).

    Returns
    -------
    rotations : ndarray, shape (72 * 8**order, 3, 3)
    """
    if not step_deg > 0:
        raise ValueError(f"step {step_deg} deg: expected > 0")
    order = 0
    while 60.0 / 2 ** order > step_deg:
        order += 1
        if order > max_order:
            raise ValueError(f"step {step_deg} deg needs HEALPix order > {max_order}")
    euler, _ = healpix_grid(order)
    return euler_to_matrix(euler)
