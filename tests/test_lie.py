"""numpy SO(3)/SE(3): against scipy (Rotation, expm) and closed-form identities."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from momentba_plugin.errors import GeometryError
from momentba_plugin.geometry import lie

SETTINGS = settings(max_examples=60, deadline=None)

finite = st.floats(-1.0, 1.0, allow_nan=False)
unit_axes = arrays(np.float64, 3, elements=finite).filter(lambda a: np.linalg.norm(a) > 1e-3).map(
    lambda a: a / np.linalg.norm(a))
# angles spanning the regimes that need care: tiny (Taylor series), the series/closed-form switch
# at 0.1 rad, generic, and within 1e-6 of pi
angles = st.one_of(
    st.floats(0.0, 1e-6),
    st.floats(0.09, 0.11),
    st.floats(1e-6, np.pi - 1e-6),
    st.floats(np.pi - 1e-6, np.pi - 1e-9),
)
rotvecs = st.builds(lambda axis, angle: axis * angle, unit_axes, angles)
translations = arrays(np.float64, 3, elements=st.floats(-10.0, 10.0, allow_nan=False))
twists = st.builds(lambda rho, phi: np.concatenate([rho, phi]), translations, rotvecs)


def twist_matrix(xi):
    """4x4 Lie-algebra matrix of (rho, phi) — the input of scipy's expm."""
    M = np.zeros((4, 4))
    M[:3, :3] = lie.hat(xi[3:])
    M[:3, 3] = xi[:3]
    return M


def random_poses(rng, n):
    xi = np.concatenate([rng.normal(size=(n, 3)) * 3, Rotation.random(n, random_state=rng).as_rotvec()], 1)
    return lie.se3_exp(xi)


# ------------------------------------------------------------------------------------------- SO(3)
@SETTINGS
@given(w=arrays(np.float64, 3, elements=finite), v=arrays(np.float64, 3, elements=finite))
def test_hat_is_cross_product_and_vee_inverts_it(w, v):
    np.testing.assert_allclose(lie.hat(w) @ v, np.cross(w, v), atol=1e-15)
    np.testing.assert_array_equal(lie.vee(lie.hat(w)), w)


@SETTINGS
@given(w=rotvecs)
def test_so3_exp_matches_scipy_and_expm(w):
    R = lie.so3_exp(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(R, expm(lie.hat(w)), atol=1e-13)


@SETTINGS
@given(w=rotvecs)
def test_so3_log_inverts_exp_below_pi(w):
    # angles strictly below pi: the rotation vector is unique
    np.testing.assert_allclose(lie.so3_log(lie.so3_exp(w)), w, atol=1e-14)


@SETTINGS
@given(axis=unit_axes, delta=st.floats(0.0, 1e-6))
def test_so3_log_near_and_at_pi(axis, delta):
    R = Rotation.from_rotvec(axis * (np.pi - delta)).as_matrix()
    w = lie.so3_log(R)
    assert np.linalg.norm(w) <= np.pi + 1e-15
    assert np.linalg.norm(w) == pytest.approx(np.pi - delta, abs=1e-14)
    np.testing.assert_allclose(lie.so3_exp(w), R, atol=1e-14)


def test_so3_log_exact_half_turns_and_identity():
    for R, angle in [(np.diag([1.0, -1.0, -1.0]), np.pi), (np.diag([-1.0, 1.0, -1.0]), np.pi),
                     (np.diag([-1.0, -1.0, 1.0]), np.pi), (np.eye(3), 0.0)]:
        w = lie.so3_log(R)
        assert np.linalg.norm(w) == pytest.approx(angle, abs=1e-15)
        np.testing.assert_allclose(lie.so3_exp(w), R, atol=1e-15)


@SETTINGS
@given(w=rotvecs)
def test_so3_log_matches_scipy(w):
    R = lie.so3_exp(w)
    np.testing.assert_allclose(lie.so3_log(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-12)


@SETTINGS
@given(axis=unit_axes, angle=angles)
def test_rotation_angle_exact_at_tiny_and_near_pi(axis, angle):
    R = lie.so3_exp(axis * angle)
    # arccos((tr - 1)/2) would return 0 for angle < ~1e-8; atan2 keeps full relative precision
    assert lie.rotation_angle(R) == pytest.approx(angle, rel=1e-12, abs=1e-15)


@SETTINGS
@given(w=rotvecs)
def test_left_jacobian_matches_finite_differences(w):
    # definition of the left Jacobian: exp(w + dw) = exp(J_l(w) dw) exp(w) to first order
    h = 1e-6
    R = lie.so3_exp(w)
    cols = [(lie.so3_log(lie.so3_exp(w + h * e) @ R.T) - lie.so3_log(lie.so3_exp(w - h * e) @ R.T)) / (2 * h)
            for e in np.eye(3)]
    if np.linalg.norm(w) > np.pi - 1e-3:
        return  # finite differences would step across pi
    np.testing.assert_allclose(lie.so3_left_jacobian(w), np.stack(cols, 1), atol=1e-8)


@SETTINGS
@given(axis=unit_axes, angle=st.one_of(st.floats(0.0, 1e-3), st.floats(0.05, 0.2), st.floats(0.2, 1.0)))
def test_left_jacobian_matches_power_series_to_machine_precision(axis, angle):
    # J_l(w) = sum_n hat(w)^n / (n+1)!, summed to convergence: an independent reference that is exact
    # to ~1e-16 for |w| <= 1 and checks both the Taylor branch and the closed form around the switch
    W = lie.hat(axis * angle)
    J_ref, term = np.eye(3), np.eye(3)
    for n in range(1, 30):
        term = term @ W / (n + 1)
        J_ref = J_ref + term
    np.testing.assert_allclose(lie.so3_left_jacobian(axis * angle), J_ref, rtol=0, atol=4e-16)
    np.testing.assert_allclose(lie.so3_left_jacobian_inv(axis * angle), np.linalg.inv(J_ref), rtol=0, atol=2e-15)


@SETTINGS
@given(w=rotvecs)
def test_left_jacobian_inverse(w):
    np.testing.assert_allclose(lie.so3_left_jacobian_inv(w) @ lie.so3_left_jacobian(w), np.eye(3), atol=1e-12)


# ------------------------------------------------------------------------------------------- SE(3)
@SETTINGS
@given(xi=twists)
def test_se3_exp_matches_expm_and_log_inverts_it(xi):
    T = lie.se3_exp(xi)
    np.testing.assert_allclose(T, expm(twist_matrix(xi)), atol=1e-11)
    np.testing.assert_allclose(lie.se3_log(T), xi, atol=1e-10)


@SETTINGS
@given(xi=twists, xi_T=twists)
def test_adjoint_identity(xi, xi_T):
    T = lie.se3_exp(xi_T)
    lhs = lie.se3_exp(lie.se3_adjoint(T) @ xi)
    rhs = T @ lie.se3_exp(xi) @ np.linalg.inv(T)
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)


def test_inverse_compose_and_batches():
    rng = np.random.default_rng(0)
    A, B = random_poses(rng, 8).reshape(2, 4, 4, 4), random_poses(rng, 8).reshape(2, 4, 4, 4)
    np.testing.assert_allclose(lie.se3_inverse(A), np.linalg.inv(A), atol=1e-12)
    np.testing.assert_allclose(lie.se3_compose(A, B)[1, 2], A[1, 2] @ B[1, 2], atol=1e-12)
    np.testing.assert_allclose(lie.se3_compose(A, B[0, 0]), A @ B[0, 0], atol=1e-12)  # broadcasting
    xi = lie.se3_log(A)
    assert xi.shape == (2, 4, 6)
    np.testing.assert_allclose(lie.se3_exp(xi), A, atol=1e-12)
    assert lie.se3_adjoint(A).shape == (2, 4, 6, 6)


def test_transform_points_shapes_and_values():
    rng = np.random.default_rng(1)
    T = random_poses(rng, 3)
    P = rng.normal(size=(3, 5, 3))
    expected = np.stack([(T[i] @ np.c_[P[i], np.ones(5)].T).T[:, :3] for i in range(3)])
    np.testing.assert_allclose(lie.transform_points(T, P), expected, atol=1e-12)
    np.testing.assert_allclose(lie.transform_points(T[0], P[0]), expected[0], atol=1e-12)
    assert lie.transform_points(T, P[0]).shape == (3, 5, 3)  # one point set under several poses
    np.testing.assert_allclose(lie.transform_points(lie.se3_inverse(T), lie.transform_points(T, P)), P, atol=1e-12)


# -------------------------------------------------------------------------------------- quaternions
@SETTINGS
@given(w=rotvecs)
def test_quaternion_round_trip_matches_scipy(w):
    R = lie.so3_exp(w)
    q = lie.rotation_to_quaternion(R)
    assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    ref = Rotation.from_matrix(R).as_quat(canonical=True)
    if q[3] > 1e-9:  # at qw = 0 (half turn) q and -q are both canonical
        np.testing.assert_allclose(q, ref, atol=1e-14)
    np.testing.assert_allclose(lie.quaternion_to_rotation(q), R, atol=1e-14)


@SETTINGS
@given(q=arrays(np.float64, 4, elements=st.floats(-2.0, 2.0, allow_nan=False)).filter(lambda q: np.linalg.norm(q) > 1e-3))
def test_quaternion_to_rotation_matches_scipy(q):
    np.testing.assert_allclose(lie.quaternion_to_rotation(q), Rotation.from_quat(q).as_matrix(), atol=1e-14)


def test_pose_tq_round_trip_batched():
    rng = np.random.default_rng(2)
    t = rng.normal(size=(7, 3))
    q = Rotation.random(7, random_state=rng).as_quat(canonical=True)
    T = lie.pose_from_tq(t, q)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-14)
    t2, q2 = lie.pose_to_tq(T)
    np.testing.assert_allclose(t2, t)
    np.testing.assert_allclose(q2, q, atol=1e-14)


def test_zero_quaternion_is_rejected():
    with pytest.raises(GeometryError, match="quaternion"):
        lie.quaternion_to_rotation([0.0, 0.0, 0.0, 0.0])


# ------------------------------------------------------------------------------------------ checks
def test_is_valid_pose_and_check_pose():
    T = random_poses(np.random.default_rng(3), 4)
    assert lie.is_valid_pose(T[0]) and lie.is_valid_pose(T).all()
    bad = T.copy()
    bad[1, 0, 0] = np.nan
    bad[2, :3, :3] *= 1.01                      # not orthonormal
    bad[3, :3, :3] = np.diag([1.0, 1.0, -1.0])  # reflection (det -1)
    np.testing.assert_array_equal(lie.is_valid_pose(bad), [True, False, False, False])
    row = T[0].copy()
    row[3, 0] = 1e-3
    assert not lie.is_valid_pose(row)
    assert not lie.is_valid_pose(np.eye(3))
    assert lie.check_pose(T, "T_wc").dtype == np.float64
    with pytest.raises(GeometryError, match=r"T_cw.*index \(1,\)"):
        lie.check_pose(bad, "T_cw")
    with pytest.raises(GeometryError, match="initial pose.*shape"):
        lie.check_pose(np.eye(3), "initial pose")


@pytest.mark.parametrize("fn, arg", [(lie.so3_exp, np.zeros(4)), (lie.so3_log, np.eye(4)), (lie.se3_exp, np.zeros(3)),
                                     (lie.se3_log, np.eye(3)), (lie.hat, np.zeros(2))])
def test_wrong_shapes_raise_geometry_error(fn, arg):
    with pytest.raises(GeometryError, match="expected an array of shape"):
        fn(arg)
