"""SO(3) / SE(3) on numpy float64 arrays, batched over any leading dimensions.

Conventions
-----------
* Rotation vectors ``w`` (radians, axis * angle), shape ``(..., 3)``.
* Twists ``xi = (rho, phi)``, shape ``(..., 6)``: translation part ``rho`` FIRST, rotation ``phi``
  second; ``se3_exp(xi) = [[so3_exp(phi), J_l(phi) rho], [0, 1]]``.
* Poses are 4x4 homogeneous matrices ``(..., 4, 4)``, named by direction (``T_wc`` maps camera
  points to world points, ``T_cw`` the inverse).
* Quaternions are ``(qx, qy, qz, qw)`` (scalar last, as in TUM/EuRoC trajectory files).

Every function accepts anything ``np.asarray`` accepts and returns float64 arrays.
"""
from __future__ import annotations

import numpy as np

from momentba_plugin.errors import GeometryError

#: Below this angle (radians) the coefficient functions use their Taylor series in theta².
#: The series below are truncated after theta^8, so at 0.1 the truncation error is < 1e-17 while the
#: closed forms, which cancel catastrophically near 0, are accurate to ~3e-13 relative above it.
SMALL_ANGLE_FLOAT64 = 0.1

#: Taylor coefficients, in powers of theta² (theta^0, theta^2, ..., theta^8), of
#: A = sin(t)/t, B = (1 - cos t)/t², C = (t - sin t)/t³ and D = 1/t² - cot(t/2)/(2t)
#: (the coefficient of W² in the inverse left Jacobian). Shared with `lie_torch`.
SERIES_A = (1.0, -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0)
SERIES_B = (0.5, -1.0 / 24.0, 1.0 / 720.0, -1.0 / 40320.0, 1.0 / 3628800.0)
SERIES_C = (1.0 / 6.0, -1.0 / 120.0, 1.0 / 5040.0, -1.0 / 362880.0, 1.0 / 39916800.0)
SERIES_D = (1.0 / 12.0, 1.0 / 720.0, 1.0 / 30240.0, 1.0 / 1209600.0, 1.0 / 47900160.0)


def series(coefficients, t2):
    """Evaluate sum_k c_k t2^k by Horner's rule (works on numpy arrays and torch tensors)."""
    out = coefficients[-1]
    for c in coefficients[-2::-1]:
        out = out * t2 + c
    return out


def _as_vectors(x, n: int, name: str) -> np.ndarray:
    """``x`` as a float64 array whose last dimension is ``n``; GeometryError otherwise."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != n:
        raise GeometryError(f"{name}: expected an array of shape (..., {n}), got shape {a.shape}")
    return a


def _as_matrices(x, n: int, name: str) -> np.ndarray:
    """``x`` as a float64 array of shape ``(..., n, n)``; GeometryError otherwise."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 2 or a.shape[-2:] != (n, n):
        raise GeometryError(f"{name}: expected an array of shape (..., {n}, {n}), got shape {a.shape}")
    return a


# --------------------------------------------------------------------------------------------------
# so(3)
# --------------------------------------------------------------------------------------------------
def hat(w) -> np.ndarray:
    """Skew-symmetric matrix ``[w]_x`` with ``hat(w) @ v == cross(w, v)``; (..., 3) -> (..., 3, 3)."""
    w = _as_vectors(w, 3, "hat(w)")
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2] = -z, y
    W[..., 1, 0], W[..., 1, 2] = z, -x
    W[..., 2, 0], W[..., 2, 1] = -y, x
    return W


def vee(W) -> np.ndarray:
    """Inverse of `hat` (uses the skew part of ``W``); (..., 3, 3) -> (..., 3)."""
    W = _as_matrices(W, 3, "vee(W)")
    return 0.5 * np.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], -1)


def _rodrigues_coefficients(theta: np.ndarray):
    """A = sin(t)/t, B = (1-cos t)/t², C = (t - sin t)/t³, with Taylor series for small t."""
    small = theta < SMALL_ANGLE_FLOAT64
    t = np.where(small, 1.0, theta)  # safe denominator; the small branch ignores it
    t2 = theta * theta
    A = np.where(small, series(SERIES_A, t2), np.sin(t) / t)
    B = np.where(small, series(SERIES_B, t2), 0.5 * (np.sin(0.5 * t) / (0.5 * t)) ** 2)
    C = np.where(small, series(SERIES_C, t2), (t - np.sin(t)) / (t * t * t))
    return A, B, C


def _identity_plus(a: np.ndarray, W: np.ndarray, b: np.ndarray, W2: np.ndarray) -> np.ndarray:
    """``I + a W + b W²`` with per-matrix coefficients a, b (...,): the Rodrigues-type series."""
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * W2


def so3_exp(w) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (radians); (..., 3) -> (..., 3, 3)."""
    w = _as_vectors(w, 3, "so3_exp(w)")
    theta = np.linalg.norm(w, axis=-1)
    A, B, _ = _rodrigues_coefficients(theta)
    W = hat(w)
    return _identity_plus(A, W, B, W @ W)


def so3_log(R) -> np.ndarray:
    """Rotation vector of ``R`` with angle in [0, pi]; (..., 3, 3) -> (..., 3).

    Goes through the unit quaternion (Shepperd's method), which is accurate at every angle,
    including 0 and pi (where the axis is read from the symmetric part of ``R``).
    """
    R = _as_matrices(R, 3, "so3_log(R)")
    q = rotation_to_quaternion(R)
    v, qw = q[..., :3], q[..., 3]  # qw >= 0, so the angle 2*atan2(|v|, qw) lies in [0, pi]
    s2 = np.sum(v * v, axis=-1)
    # theta/s = 2 atan(s/qw)/s = (2/qw)(1 - (s/qw)²/3 + (s/qw)^4/5 - ...); series while s/qw < 1e-3
    small = s2 < 1e-6 * qw * qw
    qw_safe = np.where(small, qw, 1.0)
    s_safe = np.sqrt(np.where(small, 1.0, s2))
    x2 = s2 / (qw_safe * qw_safe)
    ratio = np.where(small, (2.0 / qw_safe) * (1.0 - x2 / 3.0 + x2 * x2 / 5.0), 2.0 * np.arctan2(s_safe, qw) / s_safe)
    return ratio[..., None] * v


def so3_left_jacobian(w) -> np.ndarray:
    """Left Jacobian ``J_l(w) = I + (1-cos t)/t² W + (t - sin t)/t³ W²`` of SO(3); (..., 3, 3)."""
    w = _as_vectors(w, 3, "so3_left_jacobian(w)")
    theta = np.linalg.norm(w, axis=-1)
    _, B, C = _rodrigues_coefficients(theta)
    W = hat(w)
    return _identity_plus(B, W, C, W @ W)


def so3_left_jacobian_inv(w) -> np.ndarray:
    """Inverse left Jacobian ``I - W/2 + (1/t² - cot(t/2)/(2t)) W²``; valid for |w| < 2 pi."""
    w = _as_vectors(w, 3, "so3_left_jacobian_inv(w)")
    theta = np.linalg.norm(w, axis=-1)
    small = theta < SMALL_ANGLE_FLOAT64
    t = np.where(small, 1.0, theta)
    D = np.where(small, series(SERIES_D, theta * theta), 1.0 / (t * t) - 1.0 / (2.0 * t * np.tan(0.5 * t)))
    W = hat(w)
    return np.eye(3) - 0.5 * W + D[..., None, None] * (W @ W)


def rotation_angle(R) -> np.ndarray:
    """Rotation angle of ``R`` in radians, in [0, pi]: atan2(|skew|, (tr - 1)/2), exact near 0 and pi."""
    R = _as_matrices(R, 3, "rotation_angle(R)")
    s = np.linalg.norm(vee(R), axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


# --------------------------------------------------------------------------------------------------
# Quaternions
# --------------------------------------------------------------------------------------------------
def quaternion_to_rotation(q_xyzw) -> np.ndarray:
    """Rotation matrix of the quaternion (qx, qy, qz, qw) (normalised first); (..., 4) -> (..., 3, 3)."""
    q = _as_vectors(q_xyzw, 4, "quaternion_to_rotation(q)")
    n = np.linalg.norm(q, axis=-1)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-12):
        raise GeometryError("quaternion_to_rotation: quaternions must be finite and non-zero (qx, qy, qz, qw)")
    x, y, z, w = np.moveaxis(q / n[..., None], -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotation_to_quaternion(R) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw) of ``R`` with qw >= 0 (Shepperd's method); (..., 3, 3) -> (..., 4).

    Of the four algebraically equivalent formulas, each element uses the one whose pivot
    (qw, qx, qy or qz) is largest, so no division by a small number ever happens.
    """
    R = _as_matrices(R, 3, "rotation_to_quaternion(R)")
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    # 4 * pivot² for each candidate formula: (qw, qx, qy, qz)
    pivots = np.stack([1 + tr, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    choice = np.argmax(pivots, axis=-1)
    p = 0.5 * np.sqrt(np.maximum(np.take_along_axis(pivots, choice[..., None], -1)[..., 0], 1e-300))
    f = 0.25 / p
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    candidates = np.stack([
        np.stack([d21 * f, d02 * f, d10 * f, p], -1),  # pivot qw
        np.stack([p, s01 * f, s02 * f, d21 * f], -1),  # pivot qx
        np.stack([s01 * f, p, s12 * f, d02 * f], -1),  # pivot qy
        np.stack([s02 * f, s12 * f, p, d10 * f], -1),  # pivot qz
    ], -2)
    q = np.take_along_axis(candidates, choice[..., None, None], -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


# --------------------------------------------------------------------------------------------------
# SE(3)
# --------------------------------------------------------------------------------------------------
def make_pose(R, t) -> np.ndarray:
    """4x4 pose ``[[R, t], [0, 1]]`` from (..., 3, 3) and (..., 3) (broadcast together)."""
    R = _as_matrices(R, 3, "make_pose(R)")
    t = _as_vectors(t, 3, "make_pose(t)")
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_exp(xi) -> np.ndarray:
    """Pose of the twist ``xi = (rho, phi)`` (translation first); (..., 6) -> (..., 4, 4)."""
    xi = _as_vectors(xi, 6, "se3_exp(xi)")
    rho, phi = xi[..., :3], xi[..., 3:]
    A, B, C = _rodrigues_coefficients(np.linalg.norm(phi, axis=-1))
    W = hat(phi)  # so3_exp and so3_left_jacobian of phi, sharing W, W^2 and the coefficients
    W2 = W @ W
    J = _identity_plus(B, W, C, W2)
    return make_pose(_identity_plus(A, W, B, W2), (J @ rho[..., None])[..., 0])


def se3_log(T) -> np.ndarray:
    """Twist ``(rho, phi)`` of the pose ``T`` with |phi| in [0, pi]; (..., 4, 4) -> (..., 6)."""
    T = _as_matrices(T, 4, "se3_log(T)")
    phi = so3_log(T[..., :3, :3])
    rho = (so3_left_jacobian_inv(phi) @ T[..., :3, 3, None])[..., 0]
    return np.concatenate([rho, phi], -1)


def se3_inverse(T) -> np.ndarray:
    """Inverse pose ``[[R^T, -R^T t], [0, 1]]`` (exact, no general matrix inverse)."""
    T = _as_matrices(T, 4, "se3_inverse(T)")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3, None])[..., 0])


def se3_compose(A, B) -> np.ndarray:
    """Composition ``A @ B`` of poses, batched with broadcasting (``T_ac = se3_compose(T_ab, T_bc)``)."""
    return _as_matrices(A, 4, "se3_compose(A)") @ _as_matrices(B, 4, "se3_compose(B)")


def se3_adjoint(T) -> np.ndarray:
    """Adjoint ``[[R, [t]_x R], [0, R]]`` for (rho, phi) twists: ``exp(Ad_T xi) = T exp(xi) T^-1``."""
    T = _as_matrices(T, 4, "se3_adjoint(T)")
    R, t = T[..., :3, :3], T[..., :3, 3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., :3, 3:] = hat(t) @ R
    Ad[..., 3:, 3:] = R
    return Ad


def transform_points(T, P) -> np.ndarray:
    """Apply pose(s) to points: ``R p + t``. T (4, 4) or (..., 4, 4), P (..., N, 3) -> (..., N, 3).

    Example: ``P_c = transform_points(T_cw, P_w)`` maps world points into the camera frame.
    """
    T = _as_matrices(T, 4, "transform_points(T)")
    P = _as_vectors(P, 3, "transform_points(P)")
    if P.ndim < 2:
        raise GeometryError(f"transform_points(P): expected points of shape (..., N, 3), got shape {P.shape}")
    return P @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def pose_from_tq(t, q_xyzw) -> np.ndarray:
    """Pose from translation (..., 3) and quaternion (qx, qy, qz, qw) (..., 4), as in TUM files."""
    return make_pose(quaternion_to_rotation(q_xyzw), t)


def pose_to_tq(T):
    """(t (..., 3), q_xyzw (..., 4) with qw >= 0) of the pose(s) ``T``; inverse of `pose_from_tq`."""
    T = _as_matrices(T, 4, "pose_to_tq(T)")
    return T[..., :3, 3].copy(), rotation_to_quaternion(T[..., :3, :3])


# --------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------
def _pose_defects(T: np.ndarray, atol: float) -> np.ndarray:
    """Per pose of a (..., 4, 4) array: True where it is NOT a valid rigid transform."""
    finite = np.all(np.isfinite(T), axis=(-2, -1))
    Tf = np.where(finite[..., None, None], T, 0.0)  # keep NaN out of the checks below
    R = Tf[..., :3, :3]
    ortho = np.all(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)) <= atol, axis=(-2, -1))
    det_ok = np.abs(np.linalg.det(R) - 1.0) <= atol
    row_ok = np.all(np.abs(Tf[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])) <= atol, axis=-1)
    return ~(finite & ortho & det_ok & row_ok)


def is_valid_pose(T, atol: float = 1e-6):
    """Whether ``T`` is a rigid transform: finite, R orthonormal with det +1, last row (0, 0, 0, 1).

    For a single (4, 4) pose returns a numpy bool; for (..., 4, 4) a bool array of shape (...).
    Anything not shaped (..., 4, 4) is not a pose (False).
    """
    T = np.asarray(T)
    if T.ndim < 2 or T.shape[-2:] != (4, 4) or not np.issubdtype(T.dtype, np.number):
        return np.False_
    return ~_pose_defects(T.astype(np.float64), atol)


def check_pose(T, what: str = "pose", atol: float = 1e-6) -> np.ndarray:
    """Return ``T`` as float64 if every pose in it is valid, else raise GeometryError naming ``what``."""
    a = np.asarray(T)
    if a.ndim < 2 or a.shape[-2:] != (4, 4) or not np.issubdtype(a.dtype, np.number):
        raise GeometryError(f"{what}: expected a 4x4 pose (or (..., 4, 4) poses), got shape {a.shape}, dtype {a.dtype}")
    a = a.astype(np.float64)
    bad = _pose_defects(a, atol)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.ndim else ()
        where = f" (first bad pose at index {idx}, {int(np.sum(bad))} bad in all)" if idx else ""
        raise GeometryError(
            f"{what}: not a valid rigid transform{where}: expected finite values, an orthonormal rotation "
            f"with det +1 and last row (0, 0, 0, 1) within {atol}")
    return a
