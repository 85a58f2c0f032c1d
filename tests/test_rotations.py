"""Tests of cryoalign.geometry.rotations against scipy and explicit formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.spatial.transform import Rotation

from cryoalign.geometry.rotations import (
    HANDEDNESS_FLIP,
    align_rotation_sets,
    compose,
    euler_to_matrix,
    geodesic_distance_deg,
    inverse,
    kabsch,
    matrix_to_euler,
    matrix_to_quaternion,
    matrix_to_rotvec,
    mean_rotation,
    pose_errors_deg,
    quaternion_to_matrix,
    random_rotations,
    rotvec_to_matrix,
)

J = np.diag([1.0, 1.0, -1.0])


def relion_matrix(rot: float, tilt: float, psi: float) -> np.ndarray:
    """RELION's Euler_angles2matrix written out element by element (scalar math)."""
    f, t, p = (math.radians(a) for a in (rot, tilt, psi))
    cf, sf, ct, s_t, cp, sp = (math.cos(f), math.sin(f), math.cos(t), math.sin(t),
                               math.cos(p), math.sin(p))
    return np.array([
        [cp * ct * cf - sp * sf, cp * ct * sf + sp * cf, -cp * s_t],
        [-sp * ct * cf - cp * sf, -sp * ct * sf + cp * cf, sp * s_t],
        [s_t * cf, s_t * sf, ct],
    ])


def scipy_pose(euler_deg) -> np.ndarray:
    return Rotation.from_euler("ZYZ", np.asarray(euler_deg).reshape(-1, 3),
                               degrees=True).as_matrix().transpose(0, 2, 1)


def angle_diff_deg(a, b) -> np.ndarray:
    """|a - b| modulo 360, in [0, 180]."""
    d = np.mod(np.asarray(a) - np.asarray(b), 360.0)
    return np.minimum(d, 360.0 - d)


def random_euler(rng, shape) -> np.ndarray:
    return np.stack([rng.uniform(-180, 180, shape), rng.uniform(0, 180, shape),
                     rng.uniform(-180, 180, shape)], axis=-1)


def scipy_quat(A) -> np.ndarray:
    """Canonical scalar-first quaternions from scipy (independent of the code)."""
    q = Rotation.from_matrix(np.asarray(A).reshape(-1, 3, 3)).as_quat(canonical=True)
    return q[:, [3, 0, 1, 2]]


angle = st.floats(-179.9, 179.9, allow_nan=False)
tilt_ok = st.floats(0.5, 179.5, allow_nan=False)


# ------------------------------------------------------------------------- Euler

def test_euler_to_matrix_matches_scipy_and_relion_formula():
    rng = np.random.default_rng(1)
    e = random_euler(rng, (4, 5))
    A = euler_to_matrix(e)
    assert A.shape == (4, 5, 3, 3) and A.dtype == np.float64
    np.testing.assert_allclose(A.reshape(-1, 3, 3), scipy_pose(e), atol=1e-14)
    explicit = np.array([relion_matrix(*x) for x in e.reshape(-1, 3)])
    np.testing.assert_allclose(A.reshape(-1, 3, 3), explicit, atol=1e-14)


def test_euler_to_matrix_known_values():
    # rot = 90 about z: A = Rz(-90) maps x_map -> -y_particle... check A @ e_x
    A = euler_to_matrix([90.0, 0.0, 0.0])
    np.testing.assert_allclose(A @ [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], atol=1e-15)
    # tilt = 90: map z axis goes to particle -x (A[0, 2] = -sin(tilt))
    A = euler_to_matrix([0.0, 90.0, 0.0])
    np.testing.assert_allclose(A @ [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(euler_to_matrix(np.zeros(3)), np.eye(3), atol=0)


@settings(max_examples=200, deadline=None)
@given(angle, tilt_ok, angle)
def test_euler_round_trip(rot, tilt, psi):
    out = matrix_to_euler(euler_to_matrix([rot, tilt, psi]))
    assert angle_diff_deg(out[0], rot) < 1e-8
    assert abs(out[1] - tilt) < 1e-8
    assert angle_diff_deg(out[2], psi) < 1e-8


def test_matrix_to_euler_matches_scipy_and_ranges():
    A = Rotation.random(2000, random_state=3).as_matrix()
    e = matrix_to_euler(A)
    assert e.shape == (2000, 3)
    assert np.all(e[:, 0] > -180) and np.all(e[:, 0] <= 180)
    assert np.all(e[:, 2] > -180) and np.all(e[:, 2] <= 180)
    assert np.all(e[:, 1] >= 0) and np.all(e[:, 1] <= 180)
    ref = Rotation.from_matrix(np.transpose(A, (0, 2, 1))).as_euler("ZYZ", degrees=True)
    assert np.max(angle_diff_deg(e, ref)) < 1e-8
    # batched leading shape
    assert matrix_to_euler(A.reshape(20, 100, 3, 3)).shape == (20, 100, 3)
    np.testing.assert_allclose(matrix_to_euler(A.reshape(20, 100, 3, 3)).reshape(-1, 3), e)


@pytest.mark.parametrize("rot,psi", [(180.0, 180.0), (-180.0, -180.0), (180.0, -180.0)])
def test_matrix_to_euler_boundary_range(rot, psi):
    e = matrix_to_euler(relion_matrix(rot, 60.0, psi))
    assert -180 < e[0] <= 180 and -180 < e[2] <= 180
    assert np.max(angle_diff_deg(e, [180.0, 60.0, 180.0])) < 1e-10
    # exact half turns about z are reported as +180 (not -180)
    e = matrix_to_euler(np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_array_equal(e, [0.0, 0.0, 180.0])


@pytest.mark.parametrize("rot,psi", [(30.0, 40.0), (-170.0, -50.0), (120.0, 100.0)])
def test_gimbal_lock_everything_in_psi(rot, psi):
    # tilt 0: A = Rz(-(rot + psi)), reported as (0, 0, rot + psi)
    e = matrix_to_euler(relion_matrix(rot, 0.0, psi))
    assert e[0] == 0.0 and e[1] == 0.0
    assert angle_diff_deg(e[2], rot + psi) < 1e-10
    # tilt 180 (sin(pi) ~ 1e-16): reported as (0, 180, psi - rot)
    e = matrix_to_euler(relion_matrix(rot, 180.0, psi))
    assert e[0] == 0.0 and abs(e[1] - 180.0) < 1e-10
    assert angle_diff_deg(e[2], psi - rot) < 1e-10
    for t in (0.0, 180.0):
        A = relion_matrix(rot, t, psi)
        np.testing.assert_allclose(euler_to_matrix(matrix_to_euler(A)), A, atol=1e-14)


@pytest.mark.parametrize("tilt", [1e-12, 1e-9, 1e-7, 1e-5, 1e-3,
                                  180 - 1e-12, 180 - 1e-9, 180 - 1e-7, 180 - 1e-5])
def test_near_gimbal_reconstruction_is_exact(tilt):
    rng = np.random.default_rng(4)
    for rot, psi in rng.uniform(-180, 180, (20, 2)):
        A = relion_matrix(rot, tilt, psi)
        e = matrix_to_euler(A)
        np.testing.assert_allclose(euler_to_matrix(e), A,
                                   atol=2e-15 + 1.01 * math.sin(math.radians(tilt)) * (
                                       math.sin(math.radians(tilt)) < 1e-12))
        assert abs(e[1] - tilt) < 1e-6
        assert -180 < e[0] <= 180 and -180 < e[2] <= 180


def test_noisy_non_orthogonal_input_does_not_crash():
    A = relion_matrix(10, 0, 20) * (1 + 1e-9)
    e = matrix_to_euler(A)
    assert np.all(np.isfinite(e)) and e[1] == 0.0


# ------------------------------------------------------------------ quaternions

def test_quaternion_to_matrix_matches_scipy():
    rng = np.random.default_rng(5)
    q = rng.standard_normal((3, 7, 4))
    A = quaternion_to_matrix(q)
    assert A.shape == (3, 7, 3, 3)
    ref = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(A.reshape(-1, 3, 3), ref, atol=1e-14)
    # sign invariance
    np.testing.assert_allclose(quaternion_to_matrix(-q), A, atol=1e-15)


def test_matrix_to_quaternion_matches_scipy_canonical():
    A = Rotation.random(3000, random_state=6).as_matrix()
    q = matrix_to_quaternion(A)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(q, scipy_quat(A), atol=1e-14)
    np.testing.assert_allclose(quaternion_to_matrix(q), A, atol=1e-14)


def test_matrix_to_quaternion_half_turns_and_identity():
    # 180-degree turns (w = 0): hardest case for naive trace formulas
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, -1, 1], [1, -2, 3],
                     [-1, 0, 0]], float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    A = Rotation.from_rotvec(np.pi * axes).as_matrix()
    q = matrix_to_quaternion(A)
    np.testing.assert_allclose(quaternion_to_matrix(q), A, atol=1e-14)
    np.testing.assert_allclose(q, scipy_quat(A), atol=1e-14)
    np.testing.assert_allclose(matrix_to_quaternion(np.eye(3)), [1, 0, 0, 0], atol=0)
    # near half turns
    A = Rotation.from_rotvec((np.pi - 1e-9) * axes).as_matrix()
    np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(A)), A, atol=1e-14)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4)
       .filter(lambda v: np.linalg.norm(v) > 0.1))
def test_quaternion_round_trip(v):
    q = np.asarray(v) / np.linalg.norm(v)
    q = q if q[0] >= 0 else -q
    out = matrix_to_quaternion(quaternion_to_matrix(q))
    if abs(q[0]) > 1e-6:  # away from the w = 0 sign ambiguity
        np.testing.assert_allclose(out, q, atol=1e-12)
    else:
        assert min(np.abs(out - q).max(), np.abs(out + q).max()) < 1e-12


# ------------------------------------------------------------- rotation vectors

def test_rotvec_matches_scipy():
    rng = np.random.default_rng(7)
    v = rng.standard_normal((500, 3))
    v *= (rng.uniform(0, np.pi - 1e-3, 500) / np.linalg.norm(v, axis=1))[:, None]
    A = rotvec_to_matrix(v)
    np.testing.assert_allclose(A, Rotation.from_rotvec(v).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(matrix_to_rotvec(A), v, atol=1e-12)
    np.testing.assert_allclose(matrix_to_rotvec(A), Rotation.from_matrix(A).as_rotvec(),
                               atol=1e-12)
    assert rotvec_to_matrix(v.reshape(5, 100, 3)).shape == (5, 100, 3, 3)


def test_rotvec_small_angles_and_half_turn():
    for s in (0.0, 1e-20, 1e-10, 1e-5):
        v = s * np.array([0.3, -0.4, 0.5])
        np.testing.assert_allclose(rotvec_to_matrix(v), Rotation.from_rotvec(v).as_matrix(),
                                   atol=1e-16)
        np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(v)), v,
                                   atol=1e-16, rtol=1e-9)
    v = np.pi * np.array([0.0, 0.6, 0.8])
    out = matrix_to_rotvec(rotvec_to_matrix(v))
    assert abs(np.linalg.norm(out) - np.pi) < 1e-12
    np.testing.assert_allclose(rotvec_to_matrix(out), rotvec_to_matrix(v), atol=1e-14)


# ----------------------------------------------------------- group operations

def test_compose_and_inverse_semantics():
    ra, rb = Rotation.random(10, random_state=8), Rotation.random(10, random_state=9)
    A, B = ra.as_matrix(), rb.as_matrix()
    C = compose(A, B)
    np.testing.assert_allclose(C, (ra * rb).as_matrix(), atol=1e-14)
    x = np.array([0.2, -1.0, 0.7])
    np.testing.assert_allclose(C @ x, ra.apply(rb.apply(x)), atol=1e-14)  # B first
    np.testing.assert_allclose(inverse(A), ra.inv().as_matrix(), atol=1e-14)
    np.testing.assert_allclose(compose(A, inverse(A)), np.broadcast_to(np.eye(3), A.shape),
                               atol=1e-14)
    # broadcasting
    assert compose(A[:, None], B[None]).shape == (10, 10, 3, 3)


def test_geodesic_distance_matches_scipy():
    ra, rb = Rotation.random(1000, random_state=10), Rotation.random(1000, random_state=11)
    d = geodesic_distance_deg(ra.as_matrix(), rb.as_matrix())
    ref = np.rad2deg((ra * rb.inv()).magnitude())
    np.testing.assert_allclose(d, ref, atol=1e-10)
    np.testing.assert_allclose(geodesic_distance_deg(rb.as_matrix(), ra.as_matrix()), d,
                               atol=1e-10)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-6, 1e-3, 1.0, 90.0, 179.0,
                                   180.0 - 1e-6, 180.0])
def test_geodesic_distance_accurate_small_and_large(theta):
    ra = Rotation.random(random_state=12)
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    A = ra.as_matrix()
    B = (Rotation.from_rotvec(np.deg2rad(theta) * axis) * ra).as_matrix()
    d = float(geodesic_distance_deg(A, B))
    assert abs(d - theta) <= 1e-6 * max(theta, 1e-3) + 1e-12
    assert 0.0 <= d <= 180.0


def test_random_rotations_haar():
    rng = np.random.default_rng(13)
    A = random_rotations(20000, rng)
    assert A.shape == (20000, 3, 3)
    np.testing.assert_allclose(np.linalg.det(A), 1.0, atol=1e-12)
    np.testing.assert_allclose(A @ A.transpose(0, 2, 1), np.broadcast_to(np.eye(3), A.shape),
                               atol=1e-13)
    # Haar: rotation angle has CDF (t - sin t) / pi on [0, pi]; E[A] = 0
    t = np.deg2rad(geodesic_distance_deg(A, np.eye(3)))
    assert stats.kstest(t, lambda x: (x - np.sin(x)) / np.pi).pvalue > 1e-3
    assert np.abs(A.mean(axis=0)).max() < 5 * np.sqrt(1 / 3 / 20000)
    # reproducible from the generator state
    np.testing.assert_array_equal(random_rotations(5, np.random.default_rng(1)),
                                  random_rotations(5, np.random.default_rng(1)))


# ---------------------------------------------------------------------- Kabsch

def test_kabsch_exact_and_against_scipy():
    rng = np.random.default_rng(14)
    R0 = Rotation.random(random_state=15).as_matrix()
    P = rng.standard_normal((50, 3))
    np.testing.assert_allclose(kabsch(P, P @ R0.T), R0, atol=1e-12)
    Q = P @ R0.T + 0.3 * rng.standard_normal((50, 3))
    w = rng.uniform(0.1, 2.0, 50)
    R = kabsch(P, Q, w)
    ref, _ = Rotation.align_vectors(Q, P, weights=w)  # Q ≈ ref.apply(P)
    np.testing.assert_allclose(R, ref.as_matrix(), atol=1e-10)
    assert abs(np.linalg.det(R) - 1) < 1e-12

    def cost(M):
        return np.sum(w * np.sum((P @ M.T - Q) ** 2, axis=1))

    for D in Rotation.random(50, random_state=16).as_matrix():
        small = Rotation.from_matrix(D).as_rotvec() * 0.01
        assert cost(R) <= cost(Rotation.from_rotvec(small).as_matrix() @ R) + 1e-12


@pytest.mark.parametrize("spread_deg", [3.0, 60.0])
def test_mean_rotation_matches_scipy_weighted_mean(spread_deg):
    """The weighted chordal mean of a batch of rotation sets equals scipy's
    ``Rotation.mean`` (quaternion eigenvector method), for tight and wide sets."""
    rng = np.random.default_rng(21)
    centre = Rotation.random(4, random_state=22)
    sets = np.stack([(c * Rotation.from_rotvec(np.radians(spread_deg) * rng.normal(size=(9, 3)))).as_matrix()
                     for c in centre])                                   # (4, 9, 3, 3)
    w = rng.uniform(0.0, 1.0, (4, 9))
    got = mean_rotation(sets, w)
    for g, r, wi in zip(got, sets, w):
        np.testing.assert_allclose(g, Rotation.from_matrix(r).mean(weights=wi).as_matrix(), atol=1e-9)
    one = mean_rotation(sets[:, :1], np.ones((4, 1)))                      # one rotation: itself
    np.testing.assert_allclose(one, sets[:, 0], atol=1e-12)


def test_kabsch_reflection_is_fixed():
    rng = np.random.default_rng(17)
    P = rng.standard_normal((30, 3)) * [3.0, 2.0, 0.5]
    M = np.diag([1.0, 1.0, -1.0]) @ Rotation.random(random_state=18).as_matrix()
    Q = P @ M.T  # the best orthogonal map is a reflection
    R = kabsch(P, Q)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-13)
    ref, _ = Rotation.align_vectors(Q, P)
    np.testing.assert_allclose(R, ref.as_matrix(), atol=1e-9)


# ------------------------------------------------------------ pose-set alignment

def _noisy(A, sigma_deg, rng):
    v = rng.standard_normal((len(A), 3)) * np.deg2rad(sigma_deg)
    return Rotation.from_rotvec(v).as_matrix() @ A


def test_align_rotation_sets_recovers_global_rotation():
    rng = np.random.default_rng(19)
    T = Rotation.random(500, random_state=20).as_matrix()
    G0 = Rotation.random(random_state=21).as_matrix()
    E = _noisy(T @ G0.T, 1.0, rng)  # estimated_i @ G0 ≈ truth_i
    G, flipped, aligned = align_rotation_sets(E, T)
    assert not flipped
    assert geodesic_distance_deg(G, G0) < 0.3
    np.testing.assert_allclose(aligned, E @ G, atol=1e-14)
    err = pose_errors_deg(E, T)
    ref = np.rad2deg((Rotation.from_matrix(E @ G) * Rotation.from_matrix(T).inv())
                     .magnitude())
    np.testing.assert_allclose(err, ref, atol=1e-9)
    assert np.median(err) < 2.5  # noise ~ 1 deg per axis
    # the other construction: estimated = truth @ G0  =>  G = G0^T
    G, flipped, _ = align_rotation_sets(T @ G0, T)
    assert not flipped and geodesic_distance_deg(G, G0.T) < 1e-10


def test_align_rotation_sets_map_interpretation():
    # V_true(r) = V_est(G r): a particle of V_true with pose T equals one of V_est with
    # pose T @ G.T. Check on a point "density" (positions): x_particle = A x_map.
    G0 = Rotation.random(random_state=22).as_matrix()
    T = Rotation.random(50, random_state=23).as_matrix()
    x_true = np.array([0.3, -0.2, 0.9])  # atom in the true map
    x_est = G0 @ x_true                  # V_est(G0 r) = V_true(r) puts it at G0 x_true
    E = T @ G0.T
    np.testing.assert_allclose(E @ x_est, T @ x_true, atol=1e-14)
    G, _, _ = align_rotation_sets(E, T)
    np.testing.assert_allclose(G, G0, atol=1e-12)


def test_align_rotation_sets_handedness_flip():
    rng = np.random.default_rng(24)
    T = Rotation.random(400, random_state=25).as_matrix()
    G0 = Rotation.random(random_state=26).as_matrix()
    E = J @ _noisy(T @ G0.T, 0.5, rng) @ J  # mirrored estimates
    G, flipped, aligned = align_rotation_sets(E, T, allow_flip=True)
    assert flipped
    assert geodesic_distance_deg(G, G0) < 0.2
    np.testing.assert_allclose(aligned, J @ E @ J @ G, atol=1e-14)
    assert np.median(pose_errors_deg(E, T, allow_flip=True)) < 1.5
    # without the flip the fit is poor; with an unflipped set the flip is not chosen
    assert np.median(pose_errors_deg(E, T, allow_flip=False)) > 20
    _, flipped, _ = align_rotation_sets(J @ E @ J, T, allow_flip=True)
    assert not flipped
    np.testing.assert_array_equal(HANDEDNESS_FLIP, J)


def test_align_rotation_sets_is_optimal():
    rng = np.random.default_rng(27)
    T = Rotation.random(100, random_state=28).as_matrix()
    E = _noisy(T @ Rotation.random(random_state=29).as_matrix(), 10.0, rng)
    G, _, _ = align_rotation_sets(E, T)

    def cost(M):
        return np.sum((E @ M - T) ** 2)

    for D in Rotation.random(30, random_state=30):
        P = Rotation.from_rotvec(D.as_rotvec() * 0.02).as_matrix()
        assert cost(G) <= cost(G @ P) + 1e-12
