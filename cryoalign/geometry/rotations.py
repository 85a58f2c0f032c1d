"""Rotations: RELION Euler angles, quaternions, rotation vectors, distances, alignment.

Conventions (used throughout :mod:`cryoalign`)
-----------------------------------------------
* A **pose** is a proper rotation matrix ``A`` (shape ``(..., 3, 3)``, float64) acting on
  column vectors ``(x, y, z)``; it takes map coordinates to particle coordinates:
  ``r_particle = A @ r_map``. A particle image/subtomogram is therefore
  ``P(r_particle) = V(A.T @ r_particle)``.
* **Euler angles** are RELION's ``(rot, tilt, psi)`` in degrees, ZYZ, with
  ``phi = rot, theta = tilt, psi = psi``::

      A = [[ cψcθcφ - sψsφ,   cψcθsφ + sψcφ,  -cψsθ],
           [-sψcθcφ - cψsφ,  -sψcθsφ + cψcφ,   sψsθ],
           [ sθcφ,            sθsφ,             cθ ]]

  which equals RELION's ``Euler_angles2matrix`` and
  ``scipy.spatial.transform.Rotation.from_euler("ZYZ", [rot, tilt, psi],
  degrees=True).as_matrix().T``. :func:`matrix_to_euler` returns RELION's ranges:
  ``rot, psi`` in ``(-180, 180]``, ``tilt`` in ``[0, 180]``.
  **Gimbal lock** (``sin(tilt) < 1e-12``): as in RELION's ``Euler_matrix2angles`` the
  tilt is set to exactly 0 or 180, ``rot = 0`` and the whole in-plane angle goes into
  ``psi`` (``psi = rot + psi`` for tilt 0, ``psi = psi - rot`` for tilt 180). The
  threshold is smaller than RELION's ``16 * FLT_EPSILON`` because ``psi`` is always taken
  from the well-conditioned in-plane block given ``rot``, so
  ``euler_to_matrix(matrix_to_euler(A))`` reproduces ``A`` to ~1e-15 at any tilt
  (to ``sin(tilt) <= 1e-12`` inside the gimbal branch).
* **Quaternions** are unit, scalar-first ``(w, x, y, z)``, canonical ``w >= 0`` (for
  ``w == 0`` the first non-zero of ``x, y, z`` is positive, as scipy's ``canonical``);
  ``quaternion_to_matrix(q) == A`` (the usual active rotation, as scipy's).
* **Rotation vectors** are ``axis * angle`` (radians), angle in ``[0, pi]``, and
  represent ``A`` itself (``rotvec_to_matrix(v) == A``, as scipy's).
* :func:`compose` ``(A, B) = A @ B`` applies ``B`` first, then ``A``.
* Global frame ambiguity (:func:`align_rotation_sets`): an estimated pose set is
  defined up to a rotation of the map frame. We return ``G`` with
  ``estimated_i @ G ≈ truth_i``; equivalently the true map is the estimated map
  resampled as ``V_true(r) = V_est(G @ r)`` (then ``estimated_i = truth_i @ G.T``).
  The handedness flip is ``J = diag(1, 1, -1)``: a mirrored map ``V(J r)`` has poses
  ``J A_i J`` with identical projections along z.

All functions are batched over leading dimensions and return float64 numpy arrays.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "euler_to_matrix",
    "matrix_to_euler",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "compose",
    "inverse",
    "geodesic_distance_deg",
    "random_rotations",
    "kabsch",
    "align_rotation_sets",
    "pose_errors_deg",
    "HANDEDNESS_FLIP",
]

#: The handedness flip ``J = diag(1, 1, -1)`` (poses of a mirrored map are ``J A J``).
HANDEDNESS_FLIP = np.diag([1.0, 1.0, -1.0])

# Gimbal-lock threshold on sin(tilt) (RELION uses 16 * FLT_EPSILON; see module docstring).
_GIMBAL_EPS = 1e-12


def _as_matrices(A) -> np.ndarray:
    A = np.asarray(A, dtype=np.float64)
    if A.shape[-2:] != (3, 3):
        raise ValueError(f"expected rotation matrices of shape (..., 3, 3), got {A.shape}")
    return A


def _wrap_deg(x: np.ndarray) -> np.ndarray:
    """Wrap angles (degrees) into ``(-180, 180]``."""
    y = np.mod(x + 180.0, 360.0) - 180.0
    return np.where(y <= -180.0, y + 360.0, y)


# --------------------------------------------------------------------------- Euler


def euler_to_matrix(euler_deg) -> np.ndarray:
    """RELION ZYZ Euler angles to pose matrices.

    Parameters
    ----------
    euler_deg : array_like, shape (..., 3)
        ``(rot, tilt, psi)`` in degrees.

    Returns
    -------
    A : ndarray, shape (..., 3, 3)
        Map-to-particle rotation (``r_particle = A @ r_map``), RELION's
        ``Euler_angles2matrix``.
    """
    e = np.deg2rad(np.asarray(euler_deg, dtype=np.float64))
    if e.shape[-1:] != (3,):
        raise ValueError(f"expected Euler angles of shape (..., 3), got {e.shape}")
    cf, sf = np.cos(e[..., 0]), np.sin(e[..., 0])
    ct, st = np.cos(e[..., 1]), np.sin(e[..., 1])
    cp, sp = np.cos(e[..., 2]), np.sin(e[..., 2])
    A = np.empty(e.shape[:-1] + (3, 3))
    A[..., 0, 0] = cp * ct * cf - sp * sf
    A[..., 0, 1] = cp * ct * sf + sp * cf
    A[..., 0, 2] = -cp * st
    A[..., 1, 0] = -sp * ct * cf - cp * sf
    A[..., 1, 1] = -sp * ct * sf + cp * cf
    A[..., 1, 2] = sp * st
    A[..., 2, 0] = st * cf
    A[..., 2, 1] = st * sf
    A[..., 2, 2] = ct
    return A


def matrix_to_euler(A) -> np.ndarray:
    """Pose matrices to RELION ZYZ Euler angles.

    Parameters
    ----------
    A : array_like, shape (..., 3, 3)
        Proper rotation matrices (map to particle).

    Returns
    -------
    euler_deg : ndarray, shape (..., 3)
        ``(rot, tilt, psi)`` in degrees; ``rot, psi`` in ``(-180, 180]``, ``tilt`` in
        ``[0, 180]``. At gimbal lock (``sin(tilt) < 1e-12``) tilt is exactly 0 or 180,
        ``rot = 0`` and the in-plane angle is in ``psi`` (RELION's choice).
    """
    A = _as_matrices(A)
    sin_t = 0.5 * (np.hypot(A[..., 0, 2], A[..., 1, 2]) + np.hypot(A[..., 2, 0], A[..., 2, 1]))
    gimbal = sin_t < _GIMBAL_EPS
    tilt = np.arctan2(np.where(gimbal, 0.0, sin_t), A[..., 2, 2])
    # rot from the third row (exact away from gimbal lock).
    rot = np.where(gimbal, 0.0, np.arctan2(A[..., 2, 1], A[..., 2, 0]))
    # psi from the well-conditioned in-plane block given rot:
    #   A00 + A11 = (1 + cθ) cos(φ + ψ),  A01 - A10 = (1 + cθ) sin(φ + ψ)
    #   A11 - A00 = (1 - cθ) cos(φ - ψ),  -(A01 + A10) = (1 - cθ) sin(φ - ψ)
    plus = np.arctan2(A[..., 0, 1] - A[..., 1, 0], A[..., 0, 0] + A[..., 1, 1])
    minus = np.arctan2(-(A[..., 0, 1] + A[..., 1, 0]), A[..., 1, 1] - A[..., 0, 0])
    psi = np.where(A[..., 2, 2] >= 0.0, plus - rot, rot - minus)
    out = np.stack([rot, tilt, psi], axis=-1)
    out = np.rad2deg(out)
    out[..., 0] = _wrap_deg(out[..., 0])
    out[..., 2] = _wrap_deg(out[..., 2])
    out[..., 0] = np.where(gimbal, 0.0, out[..., 0])
    return out


# ---------------------------------------------------------------------- quaternions


def _canonical_quaternion(q: np.ndarray) -> np.ndarray:
    """Flip signs so that w >= 0 (for w == 0: first non-zero of x, y, z positive)."""
    sign = np.sign(q[..., 0])
    for k in (1, 2, 3):
        sign = np.where(sign == 0, np.sign(q[..., k]), sign)
    sign = np.where(sign == 0, 1.0, sign)
    return q * sign[..., None]


def quaternion_to_matrix(q) -> np.ndarray:
    """Unit quaternions to rotation matrices.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Scalar-first ``(w, x, y, z)``; normalised here (any sign).

    Returns
    -------
    A : ndarray, shape (..., 3, 3)
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"expected quaternions of shape (..., 4), got {q.shape}")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    A = np.empty(q.shape[:-1] + (3, 3))
    A[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    A[..., 0, 1] = 2.0 * (x * y - w * z)
    A[..., 0, 2] = 2.0 * (x * z + w * y)
    A[..., 1, 0] = 2.0 * (x * y + w * z)
    A[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    A[..., 1, 2] = 2.0 * (y * z - w * x)
    A[..., 2, 0] = 2.0 * (x * z - w * y)
    A[..., 2, 1] = 2.0 * (y * z + w * x)
    A[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return A


def matrix_to_quaternion(A) -> np.ndarray:
    """Rotation matrices to canonical unit quaternions (Shepperd's method).

    Parameters
    ----------
    A : array_like, shape (..., 3, 3)

    Returns
    -------
    q : ndarray, shape (..., 4)
        Scalar-first ``(w, x, y, z)``, unit norm, ``w >= 0``.
    """
    A = _as_matrices(A)
    a00, a01, a02 = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    a10, a11, a12 = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    a20, a21, a22 = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    tr = a00 + a11 + a22
    # Each candidate equals 4 q_k q for k = w, x, y, z; pick the largest |q_k|.
    cand = np.stack([
        np.stack([1.0 + tr, a21 - a12, a02 - a20, a10 - a01], axis=-1),
        np.stack([a21 - a12, 1.0 + 2.0 * a00 - tr, a01 + a10, a02 + a20], axis=-1),
        np.stack([a02 - a20, a01 + a10, 1.0 + 2.0 * a11 - tr, a12 + a21], axis=-1),
        np.stack([a10 - a01, a02 + a20, a12 + a21, 1.0 + 2.0 * a22 - tr], axis=-1),
    ], axis=-2)
    choice = np.argmax(np.stack([tr, a00, a11, a22], axis=-1), axis=-1)
    q = np.take_along_axis(cand, choice[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return _canonical_quaternion(q)


# ------------------------------------------------------------------ rotation vectors


def rotvec_to_matrix(v) -> np.ndarray:
    """Rotation vectors (axis * angle, radians) to rotation matrices.

    Parameters
    ----------
    v : array_like, shape (..., 3)

    Returns
    -------
    A : ndarray, shape (..., 3, 3)
    """
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1:] != (3,):
        raise ValueError(f"expected rotation vectors of shape (..., 3), got {v.shape}")
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    # sin(angle/2)/angle = 0.5 * sinc(angle / (2 pi)), accurate at angle -> 0.
    q = np.concatenate([np.cos(0.5 * angle), 0.5 * np.sinc(angle / (2.0 * np.pi)) * v], axis=-1)
    return quaternion_to_matrix(q)


def matrix_to_rotvec(A) -> np.ndarray:
    """Rotation matrices to rotation vectors.

    Parameters
    ----------
    A : array_like, shape (..., 3, 3)

    Returns
    -------
    v : ndarray, shape (..., 3)
        ``axis * angle`` with angle in ``[0, pi]`` radians (for angle pi the sign follows
        the canonical quaternion).
    """
    q = matrix_to_quaternion(A)
    n = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(n, q[..., :1])
    # angle / sin(angle/2) = 2 / sinc(angle / (2 pi)); angle in [0, pi] keeps it finite.
    return q[..., 1:] * (2.0 / np.sinc(angle / (2.0 * np.pi)))


# ---------------------------------------------------------------- group operations


def compose(A, B) -> np.ndarray:
    """Batched product ``A @ B``: apply ``B`` first, then ``A``.

    Parameters
    ----------
    A, B : array_like, shape (..., 3, 3)
        Broadcast against each other.

    Returns
    -------
    C : ndarray, shape (..., 3, 3)
    """
    return np.matmul(_as_matrices(A), _as_matrices(B))


def inverse(A) -> np.ndarray:
    """Inverse rotations (transposes).

    Parameters
    ----------
    A : array_like, shape (..., 3, 3)

    Returns
    -------
    A_inv : ndarray, shape (..., 3, 3)
    """
    return np.swapaxes(_as_matrices(A), -1, -2).copy()


def geodesic_distance_deg(A, B) -> np.ndarray:
    """Geodesic (rotation-angle) distance between rotations.

    The angle of ``A @ B.T`` from ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)`` (clipped),
    accurate both near 0 and near 180 degrees.

    Parameters
    ----------
    A, B : array_like, shape (..., 3, 3)
        Broadcast against each other.

    Returns
    -------
    angle_deg : ndarray, shape (...)
        In ``[0, 180]`` degrees.
    """
    R = np.matmul(_as_matrices(A), np.swapaxes(_as_matrices(B), -1, -2))
    s = 0.5 * np.sqrt((R[..., 2, 1] - R[..., 1, 2]) ** 2 + (R[..., 0, 2] - R[..., 2, 0]) ** 2
                      + (R[..., 1, 0] - R[..., 0, 1]) ** 2)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.rad2deg(np.arctan2(np.clip(s, 0.0, 1.0), np.clip(c, -1.0, 1.0)))


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform (Haar) random rotations from normalised Gaussian quaternions.

    Parameters
    ----------
    n : int
        Number of rotations.
    rng : numpy.random.Generator

    Returns
    -------
    A : ndarray, shape (n, 3, 3)
    """
    q = rng.standard_normal((int(n), 4))
    return quaternion_to_matrix(q)


# ------------------------------------------------------------------------ alignment


def _project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest proper rotation (Frobenius) to each 3x3 matrix ``M``."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(np.matmul(U, Vt)))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = d
    return np.matmul(U * D[..., None, :], Vt)


def mean_rotation(rotations, weights) -> np.ndarray:
    """Weighted chordal L2 mean of rotations ``(..., K, 3, 3)`` with weights ``(..., K)``:
    the proper rotation nearest (Frobenius) to ``sum_k w_k R_k``, i.e. the minimiser of
    ``sum_k w_k |R_k - M|_F^2`` (scipy's ``Rotation.mean``). Returns ``(..., 3, 3)``."""
    return _project_to_so3(np.einsum("...k,...kij->...ij", np.asarray(weights, float),
                                     np.asarray(rotations, float)))


def kabsch(points_from, points_to, weights=None) -> np.ndarray:
    """Proper rotation best mapping one point set onto another (Kabsch).

    Minimises ``sum_i w_i |R @ p_from_i - p_to_i|^2`` over proper rotations (det +1; the
    reflection case is fixed by flipping the smallest singular direction). The points are
    used **as given** (no centring): centre both sets first to remove a translation.

    Parameters
    ----------
    points_from, points_to : array_like, shape (N, 3)
    weights : array_like, shape (N,), optional
        Non-negative weights (default all ones).

    Returns
    -------
    R : ndarray, shape (3, 3)
    """
    P = np.asarray(points_from, dtype=np.float64)
    Q = np.asarray(points_to, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"expected two (N, 3) point sets, got {P.shape} and {Q.shape}")
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(P),):
        raise ValueError(f"expected weights of shape ({len(P)},), got {w.shape}")
    # maximise tr(R^T H') with H' = sum w q p^T
    H = np.einsum("n,ni,nj->ij", w, Q, P)
    return _project_to_so3(H)


def align_rotation_sets(estimated, truth, allow_flip: bool = False
                        ) -> tuple[np.ndarray, bool, np.ndarray]:
    """Best global rotation (and optional handedness flip) between two pose sets.

    Finds the proper rotation ``G`` minimising ``sum_i |E_i @ G - T_i|_F^2``: the SVD
    projection onto SO(3) of the mean relative rotation ``mean_i E_i^T T_i`` (ASPIRE's
    ``register_rotations``). With ``allow_flip`` the mirrored set ``E_i -> J E_i J``
    (``J = diag(1, 1, -1)``) is tried as well and the lower residual wins.
    Interpretation: ``V_true(r) = V_est(G @ r)`` (after mirroring ``V_est(J r)`` if
    flipped), i.e. ``estimated_i = truth_i @ G.T``.

    Parameters
    ----------
    estimated, truth : array_like, shape (N, 3, 3)
    allow_flip : bool
        Also consider the handedness-flipped estimates.

    Returns
    -------
    G : ndarray, shape (3, 3)
        ``aligned_i = E'_i @ G ≈ truth_i`` with ``E' = J E J`` if flipped else ``E``.
    flipped : bool
        Whether the flipped set was chosen.
    aligned : ndarray, shape (N, 3, 3)
        The aligned estimates ``E'_i @ G``.
    """
    E = _as_matrices(estimated)
    T = _as_matrices(truth)
    if E.shape != T.shape or E.ndim != 3:
        raise ValueError(f"expected two (N, 3, 3) pose sets, got {E.shape} and {T.shape}")
    candidates = [(False, E)]
    if allow_flip:
        J = HANDEDNESS_FLIP
        candidates.append((True, J @ E @ J))
    best: tuple[float, np.ndarray, bool, np.ndarray] | None = None
    for flipped, Ec in candidates:
        M = np.mean(np.matmul(np.swapaxes(Ec, -1, -2), T), axis=0)
        G = _project_to_so3(M)
        score = float(np.sum(G * M))  # tr(G^T M): larger = smaller residual
        if best is None or score > best[0]:
            best = (score, G, flipped, Ec)
    assert best is not None                 # candidates is never empty
    _, G, flipped, Ec = best
    return G, bool(flipped), np.matmul(Ec, G)


def pose_errors_deg(estimated, truth, allow_flip: bool = False) -> np.ndarray:
    """Per-particle geodesic errors (degrees) after global alignment.

    Parameters
    ----------
    estimated, truth : array_like, shape (N, 3, 3)
    allow_flip : bool
        Passed to :func:`align_rotation_sets`.

    Returns
    -------
    errors_deg : ndarray, shape (N,)
    """
    _, _, aligned = align_rotation_sets(estimated, truth, allow_flip=allow_flip)
    return geodesic_distance_deg(aligned, truth)
