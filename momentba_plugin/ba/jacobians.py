"""Whitened reprojection residuals, the Huber cost and their analytic Jacobians (numpy, float64).

Residual of observation i: ``r_i = uv_i - pi(T_cw[c_i] X[p_i])`` (px), pinhole ``pi``.
Whitened: ``e_i = U_i r_i`` with ``U_i = L_i^T``, ``W_i = L_i L_i^T``, so ``|e_i|^2 = r_i^T W_i r_i``.
Pose perturbation is LEFT-multiplicative on T_cw: ``T <- exp(delta) T`` with
``delta = (rho, phi)`` (translation first), as g2o's VertexSE3Expmap; points: ``X <- X + dX``.
"""
from __future__ import annotations

import numpy as np


def camera_points(T_cw: np.ndarray, points: np.ndarray, cam: np.ndarray, pt: np.ndarray) -> np.ndarray:
    """Camera-frame coordinates (O, 3) of each observation's point."""
    R = T_cw[cam, :3, :3]
    return np.einsum("oij,oj->oi", R, points[pt]) + T_cw[cam, :3, 3]


def whitened_residuals(Xc: np.ndarray, uv: np.ndarray, U: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``e = U (uv - pi(Xc))``, (O, 2)."""
    fx, fy, cx, cy = K
    inv_z = 1.0 / Xc[:, 2]
    r0 = uv[:, 0] - (fx * Xc[:, 0] * inv_z + cx)
    r1 = uv[:, 1] - (fy * Xc[:, 1] * inv_z + cy)
    return np.stack([U[:, 0, 0] * r0 + U[:, 0, 1] * r1, U[:, 1, 1] * r1], axis=1)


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


def whitened_jacobians(Xc: np.ndarray, R: np.ndarray, U: np.ndarray, K: np.ndarray):
    """Jacobians of e w.r.t. the pose twist (O, 2, 6) and the world point (O, 2, 3).

    ``de/ddelta = -U dpi/dXc [I, -[Xc]_x]``, ``de/dX = -U dpi/dXc R`` (R = R_cw of each observation).
    """
    fx, fy, _, _ = K
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    iz = 1.0 / z
    # dpi/dXc rows: [fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]; A = -U dpi/dXc (O, 2, 3)
    A = np.empty((len(z), 2, 3))
    u00, u01, u11 = U[:, 0, 0], U[:, 0, 1], U[:, 1, 1]
    p0x, p0z = fx * iz, -fx * x * iz * iz
    p1y, p1z = fy * iz, -fy * y * iz * iz
    A[:, 0, 0] = -u00 * p0x
    A[:, 0, 1] = -u01 * p1y
    A[:, 0, 2] = -(u00 * p0z + u01 * p1z)
    A[:, 1, 0] = 0.0
    A[:, 1, 1] = -u11 * p1y
    A[:, 1, 2] = -u11 * p1z
    Jc = np.empty((len(z), 2, 6))
    Jc[:, :, :3] = A
    # A (-[Xc]_x) row-wise: -(a x Xc) = Xc x a
    Jc[:, :, 3:] = np.cross(Xc[:, None, :], A)
    Jp = A @ R
    return Jc, Jp


def cost(T_cw, points, cam, pt, uv, U, K, k, active=None) -> float:
    """Total Huber cost sum_i rho(e_i) over the active observations (all when None)."""
    Xc = camera_points(T_cw, points, cam, pt)
    e = whitened_residuals(Xc, uv, U, K)
    rho = huber_rho(np.einsum("oi,oi->o", e, e), k)
    return float(rho.sum() if active is None else rho[active].sum())
