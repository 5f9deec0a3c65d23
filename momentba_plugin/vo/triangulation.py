"""Two-view triangulation and the checks a new map point must pass (vectorised over points).

Pixels are undistorted (ideal pinhole) pixels; ``K`` = (fx, fy, cx, cy); poses are ``T_cw``
(world -> camera, 4x4). Information matrices ``info`` (N, 2, 2) are Sigma^-1 in px^-2.
"""
from __future__ import annotations

import numpy as np


def normalised(uv: np.ndarray, K) -> np.ndarray:
    """(N, 2) normalised image coordinates of undistorted pixels (N, 2)."""
    fx, fy, cx, cy = K
    return np.column_stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy])


def triangulate(T_cw_1: np.ndarray, T_cw_2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, K) -> np.ndarray:
    """World points (N, 3) from two views by the linear (DLT) method, solved per point.

    T_cw_1, T_cw_2: one pose (4, 4) each, or one per point (N, 4, 4). Rows of the 4x4 system are
    x P_3 - P_1 and y P_3 - P_2 for each view in normalised coordinates. Points whose homogeneous
    coordinate vanishes (rays parallel) come back as inf.
    """
    x1, x2 = normalised(uv1, K), normalised(uv2, K)
    n = len(x1)
    P1 = np.broadcast_to(np.asarray(T_cw_1)[..., :3, :], (n, 3, 4))
    P2 = np.broadcast_to(np.asarray(T_cw_2)[..., :3, :], (n, 3, 4))
    A = np.stack([x1[:, :1] * P1[:, 2] - P1[:, 0], x1[:, 1:] * P1[:, 2] - P1[:, 1],
                  x2[:, :1] * P2[:, 2] - P2[:, 0], x2[:, 1:] * P2[:, 2] - P2[:, 1]], axis=1)
    # rows scaled to unit length; the solution is the eigenvector of A^T A with the smallest
    # eigenvalue (the last right singular vector of A; eigh on 4x4 is cheaper than an SVD)
    A = A / np.linalg.norm(A, axis=2, keepdims=True)
    _, V = np.linalg.eigh(A.transpose(0, 2, 1) @ A)
    X = V[:, :, 0]
    w = X[:, 3:]
    with np.errstate(divide="ignore", invalid="ignore"):
        P = X[:, :3] / w
    return np.where(np.abs(w) > 1e-12, P, np.inf)


def camera_points(T_cw: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame coordinates of world points X (N, 3); T_cw one (4, 4) or (N, 4, 4)."""
    if T_cw.ndim == 2:
        return X @ T_cw[:3, :3].T + T_cw[:3, 3]
    return np.einsum("nij,nj->ni", T_cw[:, :3, :3], X) + T_cw[:, :3, 3]


def reprojection_chi2(T_cw: np.ndarray, X: np.ndarray, uv: np.ndarray, info: np.ndarray, K):
    """(chi2 (N,) = r^T W r with r = uv - pi(T_cw X), depth (N,) in camera z).

    Points at or behind the camera get chi2 = inf.
    """
    fx, fy, cx, cy = K
    Xc = camera_points(T_cw, X)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = uv - np.column_stack([fx * Xc[:, 0] / z + cx, fy * Xc[:, 1] / z + cy])
        chi2 = r[:, 0] ** 2 * info[:, 0, 0] + 2 * r[:, 0] * r[:, 1] * info[:, 0, 1] + r[:, 1] ** 2 * info[:, 1, 1]
    chi2 = np.where((z > 0) & np.isfinite(chi2), chi2, np.inf)
    return chi2, z


def camera_centre(T_cw: np.ndarray) -> np.ndarray:
    """Camera centre in the world (3,) (or (N, 3) for (N, 4, 4))."""
    R, t = T_cw[..., :3, :3], T_cw[..., :3, 3]
    return -np.einsum("...ji,...j->...i", R, t)


def parallax_cos(C1: np.ndarray, C2: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Cosine of the angle at each point X (N, 3) between the rays to centres C1 and C2 ((3,) or (N, 3))."""
    a, b = X - C1, X - C2
    with np.errstate(divide="ignore", invalid="ignore"):
        c = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.where(np.isfinite(c), c, 1.0)


def check_points(T_cw_1, T_cw_2, X, uv1, uv2, info1, info2, K, *, chi2_max: float, min_parallax_deg: float):
    """(consistent (N,), enough_parallax (N,)) for triangulated points X (N, 3): consistent = finite,
    in front of both cameras, reprojection chi^2 <= chi2_max in both views (Mahalanobis with each
    view's information); enough_parallax = ray angle >= min_parallax_deg. Poses (4, 4) or (N, 4, 4)."""
    finite = np.all(np.isfinite(X), axis=1)
    Xs = np.where(finite[:, None], X, 0.0)
    chi1, z1 = reprojection_chi2(T_cw_1, Xs, uv1, info1, K)
    chi2, z2 = reprojection_chi2(T_cw_2, Xs, uv2, info2, K)
    cos = parallax_cos(camera_centre(T_cw_1), camera_centre(T_cw_2), Xs)
    consistent = finite & (z1 > 0) & (z2 > 0) & (chi1 <= chi2_max) & (chi2 <= chi2_max)
    return consistent, finite & (cos <= np.cos(np.deg2rad(min_parallax_deg)))
