"""Whitened reprojection residuals, the Huber cost and their analytic Jacobians (numpy, float64).

Residual of observation i: ``r_i = uv_i - pi(T_cw[c_i] X[p_i])`` (px), pinhole ``pi``.
Whitened: ``e_i = U_i r_i`` with ``U_i = L_i^T``, ``W_i = L_i L_i^T``, so ``|e_i|^2 = r_i^T W_i r_i``.
Pose perturbation is LEFT-multiplicative on T_cw: ``T <- exp(delta) T`` with
``delta = (rho, phi)`` (translation first), as g2o's VertexSE3Expmap; points: ``X <- X + dX``.
"""
from __future__ import annotations

import numpy as np


def camera_rows(T_cw: np.ndarray, cam: np.ndarray) -> np.ndarray:
    """The rows ``[R_cw | t_cw]`` of each observation's pose, observation axis last: (3, 4, O), contiguous
    (``camera_rows(...)[:, :3]`` is the ``R_t`` of `whitened_jacobians`)."""
    return np.take(T_cw[:, :3, :].transpose(1, 2, 0), cam, axis=2)


def transform_rows(P: np.ndarray, Xw: np.ndarray) -> np.ndarray:
    """``R Xw + t`` per observation: rows ``P`` (3, 4, O) of `camera_rows`, world points ``Xw`` (3, O)."""
    return P[:, 0] * Xw[0] + P[:, 1] * Xw[1] + P[:, 2] * Xw[2] + P[:, 3]


def camera_points(T_cw: np.ndarray, points: np.ndarray, cam: np.ndarray, pt: np.ndarray) -> np.ndarray:
    """Camera-frame coordinates of each observation's point, observation axis LAST: (3, O).

    Per-observation arrays in this module are "structure of arrays" (components first, O last) so
    that every elementwise operation runs over long contiguous rows (gathered with `np.take` into
    contiguous arrays: strided views made the products 2-4x slower).
    """
    return transform_rows(camera_rows(T_cw, cam), np.take(points.T, pt, axis=1))


def whitened_residuals(Xc: np.ndarray, uv_t: np.ndarray, U_t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``e = U (uv - pi(Xc))``, (2, O); ``uv_t`` (2, O), ``U_t`` = (u00, u01, u11) rows (3, O)."""
    fx, fy, cx, cy = K
    inv_z = 1.0 / Xc[2]
    r0 = uv_t[0] - (fx * Xc[0] * inv_z + cx)
    r1 = uv_t[1] - (fy * Xc[1] * inv_z + cy)
    return np.stack([U_t[0] * r0 + U_t[1] * r1, U_t[2] * r1])


def huber_rho(s: np.ndarray, k: float) -> np.ndarray:
    """Huber on e = sqrt(s): e^2/2 (e <= k), k e - k^2/2 (e > k). ``k = inf`` gives s/2."""
    if not np.isfinite(k):
        return 0.5 * s
    e = np.sqrt(s)
    return np.where(e <= k, 0.5 * s, k * e - 0.5 * k * k)


def huber_weights(s: np.ndarray, k: float) -> np.ndarray:
    """IRLS weights w = rho'(e)/e: 1 (e <= k), k/e (e > k)."""
    if not np.isfinite(k):
        return np.ones_like(s)
    e = np.sqrt(s)
    return np.where(e <= k, 1.0, k / np.maximum(e, 1e-300))


def whitened_pose_jacobian(Xc: np.ndarray, U_t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Jacobian of e w.r.t. the pose twist, (2, 6, O): ``de/ddelta = -U dpi/dXc [I, -[Xc]_x]``;
    its first three columns are ``A = -U dpi/dXc``, (2, 3, O)."""
    fx, fy, _, _ = K
    x, y, z = Xc
    iz = 1.0 / z
    u00, u01, u11 = U_t
    p0x, p0z = fx * iz, -fx * x * iz * iz
    p1y, p1z = fy * iz, -fy * y * iz * iz
    # A = -U dpi/dXc; dpi/dXc rows: [fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]
    Jc = np.empty((2, 6, z.size))
    A = Jc[:, :3]
    A[0, 0] = -u00 * p0x
    A[0, 1] = -u01 * p1y
    A[0, 2] = -(u00 * p0z + u01 * p1z)
    A[1, 0] = 0.0
    A[1, 1] = -u11 * p1y
    A[1, 2] = -u11 * p1z
    # rotation columns: A (-[Xc]_x), row-wise Xc x a
    Jc[:, 3] = y * A[:, 2] - z * A[:, 1]
    Jc[:, 4] = z * A[:, 0] - x * A[:, 2]
    Jc[:, 5] = x * A[:, 1] - y * A[:, 0]
    return Jc


def whitened_jacobians(Xc: np.ndarray, R_t: np.ndarray, U_t: np.ndarray, K: np.ndarray):
    """Jacobians of e w.r.t. the pose twist, (2, 6, O) (`whitened_pose_jacobian`), and the world
    point, (2, 3, O): ``de/dX = -U dpi/dXc R``; ``R_t`` (3, 3, O) is R_cw of each observation
    (contiguous rows, e.g. ``camera_rows(...)[:, :3]``, for speed)."""
    Jc = whitened_pose_jacobian(Xc, U_t, K)
    A = Jc[:, :3]
    Jp = A[:, 0, None] * R_t[0] + A[:, 1, None] * R_t[1] + A[:, 2, None] * R_t[2]
    return Jc, Jp


def whitening_rows(U: np.ndarray) -> np.ndarray:
    """(O, 2, 2) upper factors -> their three non-zero entries as rows (3, O)."""
    return np.stack([U[:, 0, 0], U[:, 0, 1], U[:, 1, 1]])


def cost(T_cw, points, cam, pt, uv, U, K, k) -> float:
    """Total Huber cost sum_i rho(e_i); ``uv`` (O, 2), ``U`` (O, 2, 2) as in `Problem`."""
    e = whitened_residuals(camera_points(T_cw, points, cam, pt), uv.T, whitening_rows(U), K)
    return float(huber_rho((e * e).sum(0), k).sum())
