"""SO(3) / SE(3) on torch tensors: the same names and conventions as `momentba_plugin.geometry.lie`.

Any floating dtype, batched over leading dimensions, differentiable. Values and gradients are finite
at exactly zero angle and near pi: the small-angle coefficients use Taylor series in theta² (never
sqrt(theta²) at 0), selected with `torch.where`, and every branch that is computed but not selected
gets a safe denominator so that its gradient is finite (a NaN there would leak through `where`).

Twists are ``xi = (rho, phi)`` (translation first); poses are (..., 4, 4).
"""
from __future__ import annotations

import torch

from momentba_plugin.errors import GeometryError
from momentba_plugin.geometry.lie import (
    SERIES_A,
    SERIES_B,
    SERIES_C,
    SERIES_D,
    SMALL_ANGLE_FLOAT64,
    series,
)

#: Series threshold for dtypes coarser than float64: the closed forms of C and D lose ~eps/theta²
#: relative accuracy, the theta^8 series is exact to < 1e-10 up to 0.5 rad.
SMALL_ANGLE_FLOAT32 = 0.5


def _check(x: torch.Tensor, shape: tuple, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise GeometryError(f"{name}: expected a torch tensor, got {type(x).__name__}")
    if x.ndim < len(shape) or tuple(x.shape[-len(shape):]) != shape:
        dims = ", ".join(str(s) for s in shape)
        raise GeometryError(f"{name}: expected a tensor of shape (..., {dims}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise GeometryError(f"{name}: expected a floating-point tensor, got {x.dtype}")
    return x


def _small_angle(dtype: torch.dtype) -> float:
    return SMALL_ANGLE_FLOAT64 if dtype == torch.float64 else SMALL_ANGLE_FLOAT32


def _eye(n: int, like: torch.Tensor) -> torch.Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


def _angle_and_mask(w: torch.Tensor):
    """(theta² , safe theta (1 where small), small mask) of rotation vectors (..., 3)."""
    t2 = (w * w).sum(-1)
    thr = _small_angle(w.dtype)
    small = t2 < thr * thr
    theta = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    return t2, theta, small


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix with ``hat(w) @ v == cross(w, v)``; (..., 3) -> (..., 3, 3)."""
    _check(w, (3,), "hat(w)")
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def vee(W: torch.Tensor) -> torch.Tensor:
    """Inverse of `hat` (skew part of ``W``); (..., 3, 3) -> (..., 3)."""
    _check(W, (3, 3), "vee(W)")
    return 0.5 * torch.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], -1)


def _coefficients(w: torch.Tensor):
    """A = sin t / t, B = (1 - cos t)/t², C = (t - sin t)/t³ of rotation vectors w (...,3)."""
    t2, t, small = _angle_and_mask(w)
    A = torch.where(small, series(SERIES_A, t2), torch.sin(t) / t)
    B = torch.where(small, series(SERIES_B, t2), 0.5 * (torch.sin(0.5 * t) / (0.5 * t)) ** 2)
    C = torch.where(small, series(SERIES_C, t2), (t - torch.sin(t)) / (t * t * t))
    return A[..., None, None], B[..., None, None], C[..., None, None]


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of the rotation vector ``w`` (radians); (..., 3) -> (..., 3, 3)."""
    _check(w, (3,), "so3_exp(w)")
    A, B, _ = _coefficients(w)
    W = hat(w)
    return _eye(3, w) + A * W + B * (W @ W)


def so3_left_jacobian(w: torch.Tensor) -> torch.Tensor:
    """Left Jacobian ``I + (1 - cos t)/t² W + (t - sin t)/t³ W²``; (..., 3) -> (..., 3, 3)."""
    _check(w, (3,), "so3_left_jacobian(w)")
    _, B, C = _coefficients(w)
    W = hat(w)
    return _eye(3, w) + B * W + C * (W @ W)


def so3_left_jacobian_inv(w: torch.Tensor) -> torch.Tensor:
    """Inverse left Jacobian ``I - W/2 + (1/t² - cot(t/2)/(2t)) W²`` (|w| < 2 pi)."""
    _check(w, (3,), "so3_left_jacobian_inv(w)")
    t2, t, small = _angle_and_mask(w)
    D = torch.where(small, series(SERIES_D, t2), 1.0 / (t * t) - 1.0 / (2.0 * t * torch.tan(0.5 * t)))
    W = hat(w)
    return _eye(3, w) - 0.5 * W + D[..., None, None] * (W @ W)


def _rotation_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (x, y, z, w), w >= 0, by Shepperd's method (as `lie.rotation_to_quaternion`)."""
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    pivots = torch.stack([1 + tr, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    choice = pivots.argmax(-1, keepdim=True)
    # the chosen pivot is >= 1/2; the clamp only keeps the gradient of degenerate inputs finite
    p = 0.5 * torch.sqrt(pivots.gather(-1, choice).clamp_min(torch.finfo(R.dtype).eps))[..., 0]
    f = 0.25 / p
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    candidates = torch.stack([
        torch.stack([d21 * f, d02 * f, d10 * f, p], -1),
        torch.stack([p, s01 * f, s02 * f, d21 * f], -1),
        torch.stack([s01 * f, p, s12 * f, d02 * f], -1),
        torch.stack([s02 * f, s12 * f, p, d10 * f], -1),
    ], -2)
    q = candidates.gather(-2, choice[..., None].expand(*choice.shape[:-1], 1, 4))[..., 0, :]
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector of ``R`` with angle in [0, pi], via the quaternion; (..., 3, 3) -> (..., 3)."""
    _check(R, (3, 3), "so3_log(R)")
    q = _rotation_to_quaternion(R)
    v, qw = q[..., :3], q[..., 3]
    s2 = (v * v).sum(-1)
    # theta/s = 2 atan(s/qw)/s = (2/qw)(1 - (s/qw)²/3 + ...); the series is used while s/qw < 1e-3
    small = s2 < 1e-6 * qw * qw
    qw_safe = torch.where(small, qw, torch.ones_like(qw))
    s_safe = torch.sqrt(torch.where(small, torch.ones_like(s2), s2))
    x2 = s2 / (qw_safe * qw_safe)
    ratio_series = (2.0 / qw_safe) * (1.0 - x2 / 3.0 + x2 * x2 / 5.0)
    ratio = torch.where(small, ratio_series, 2.0 * torch.atan2(s_safe, qw) / s_safe)
    return ratio[..., None] * v


def make_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """4x4 pose ``[[R, t], [0, 1]]`` from (..., 3, 3) and (..., 3)."""
    _check(R, (3, 3), "make_pose(R)")
    _check(t, (3,), "make_pose(t)")
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3)[..., None]], -1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=R.dtype, device=R.device).expand(*batch, 1, 4)
    return torch.cat([top, bottom], -2)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Pose of the twist ``xi = (rho, phi)`` (translation first); (..., 6) -> (..., 4, 4)."""
    _check(xi, (6,), "se3_exp(xi)")
    rho, phi = xi[..., :3], xi[..., 3:]
    A, B, C = _coefficients(phi)
    W = hat(phi)
    W2 = W @ W
    I = _eye(3, xi)
    R = I + A * W + B * W2
    t = ((I + B * W + C * W2) @ rho[..., None])[..., 0]
    return make_pose(R, t)


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Twist ``(rho, phi)`` of the pose ``T`` with |phi| in [0, pi]; (..., 4, 4) -> (..., 6)."""
    _check(T, (4, 4), "se3_log(T)")
    phi = so3_log(T[..., :3, :3])
    rho = (so3_left_jacobian_inv(phi) @ T[..., :3, 3:])[..., 0]
    return torch.cat([rho, phi], -1)


def se3_inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse pose ``[[R^T, -R^T t], [0, 1]]``."""
    _check(T, (4, 4), "se3_inverse(T)")
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3:])[..., 0])


def se3_compose(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Composition ``A @ B`` (``T_ac = se3_compose(T_ab, T_bc)``), batched with broadcasting."""
    return _check(A, (4, 4), "se3_compose(A)") @ _check(B, (4, 4), "se3_compose(B)")


def se3_adjoint(T: torch.Tensor) -> torch.Tensor:
    """Adjoint ``[[R, [t]_x R], [0, R]]`` for (rho, phi) twists: ``exp(Ad_T xi) = T exp(xi) T^-1``."""
    _check(T, (4, 4), "se3_adjoint(T)")
    R, t = T[..., :3, :3], T[..., :3, 3]
    top = torch.cat([R, hat(t) @ R], -1)
    bottom = torch.cat([torch.zeros_like(R), R], -1)
    return torch.cat([top, bottom], -2)


def transform_points(T: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """``R p + t`` for T (4, 4) or (..., 4, 4) and points P (..., N, 3) -> (..., N, 3)."""
    _check(T, (4, 4), "transform_points(T)")
    _check(P, (3,), "transform_points(P)")
    if P.ndim < 2:
        raise GeometryError(f"transform_points(P): expected points of shape (..., N, 3), got {tuple(P.shape)}")
    return P @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
