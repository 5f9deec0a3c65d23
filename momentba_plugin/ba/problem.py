"""Validation and internal layout of a bundle-adjustment problem.

Frames: poses are ``T_cw`` (world -> camera, 4x4), points are in the world frame (metres),
observations are undistorted pixels (u = column, v = row) with information ``W = Sigma^-1`` in
px^-2. Every check raises `SolverError` naming the argument and what was expected.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from momentba_plugin.errors import SolverError

#: Observations whose camera-frame depth is at most this (metres) cannot be projected.
MIN_DEPTH = 1e-6


def whitening_factors(info: np.ndarray):
    """Upper factor ``U = L^T`` of ``W = L L^T`` per 2x2 block, and a validity mask.

    ``info`` (O, 2, 2). Returns (U (O, 2, 2), ok (O,)) with ``e = U r`` giving ``|e|^2 = r^T W r``.
    ``ok`` is False where W is non-finite, not symmetric (relative 1e-9) or not positive definite;
    U is the identity there so that later arithmetic stays finite.
    """
    a, b, b2, c = info[:, 0, 0], info[:, 0, 1], info[:, 1, 0], info[:, 1, 1]
    finite = np.isfinite(info).all(axis=(1, 2))
    with np.errstate(invalid="ignore", over="ignore"):
        scale = np.abs(a) + np.abs(c) + np.abs(b)
        symmetric = np.abs(b - b2) <= 1e-9 * scale
        positive = (a > 0) & (a * c - b * b > 1e-300 * scale * scale)
    ok = finite & symmetric & positive
    a = np.where(ok, a, 1.0)
    b = np.where(ok, 0.5 * (b + b2), 0.0)
    c = np.where(ok, c, 1.0)
    l11 = np.sqrt(a)
    l21 = b / l11
    l22 = np.sqrt(np.maximum(c - l21 * l21, 0.0))
    U = np.zeros((len(a), 2, 2))
    U[:, 0, 0], U[:, 0, 1], U[:, 1, 1] = l11, l21, l22
    return U, ok


def as_intrinsics(K) -> np.ndarray:
    """(fx, fy, cx, cy) as float64; accepts a 4-sequence or a 3x3 camera matrix."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (3, 3):
        K = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    if K.shape != (4,) or not np.isfinite(K).all() or K[0] <= 0 or K[1] <= 0:
        raise SolverError(f"K: expected (fx, fy, cx, cy) with fx, fy > 0 (or a 3x3 matrix), got {np.asarray(K).tolist()}")
    return K


def _index_set(values, n: int, name: str) -> np.ndarray:
    """Boolean mask of length n from a sequence of indices (or None = empty)."""
    mask = np.zeros(n, dtype=bool)
    if values is None:
        return mask
    idx = np.asarray(list(values) if not isinstance(values, np.ndarray) else values)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise SolverError(f"{name}: boolean mask must have shape ({n},), got {idx.shape}")
        return idx.copy()
    idx = idx.astype(np.int64).ravel()
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise SolverError(f"{name}: indices must lie in [0, {n}), got min {idx.min()} max {idx.max()}")
    mask[idx] = True
    return mask


@dataclass
class Problem:
    """A validated problem; observation arrays keep the caller's order.

    Attributes: T_cw (M, 4, 4), points (P, 3), cam (O,), pt (O,), uv (O, 2), U (O, 2, 2) whitening
    factors, K (4,), cam_fixed (M,) bool, pt_fixed (P,) bool, valid (O,) bool (observations usable
    at the start: valid information and positive depth), huber_k (Huber threshold on e, or inf).
    """

    T_cw: np.ndarray
    points: np.ndarray
    cam: np.ndarray
    pt: np.ndarray
    uv: np.ndarray
    U: np.ndarray
    K: np.ndarray
    cam_fixed: np.ndarray
    pt_fixed: np.ndarray
    valid: np.ndarray
    huber_k: float
    bad_info: np.ndarray
    behind: np.ndarray


def _array(x, shape_tail: tuple, name: str, dtype=np.float64) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise SolverError(f"{name}: cannot convert to a {np.dtype(dtype).name} array ({exc})") from None
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise SolverError(f"{name}: expected shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}")
    return a


def build_problem(T_cw, points, cam_idx, pt_idx, uv, info, K, *, fixed=(0,), fixed_points=None,
                  huber=5.991, invalid_info="raise") -> Problem:
    """Check every input and return a `Problem`.

    ``invalid_info``: "raise" (SolverError naming the observations) or "reject" (flag them as
    outliers). Observations behind a camera at the start are always rejected (flagged), not raised.
    ``huber`` is the threshold on e^2 (px^2 after whitening, chi^2 units); None or inf disables it.
    """
    T = _array(T_cw, (4, 4), "T_cw")
    X = _array(points, (3,), "points")
    if T.shape[0] == 0:
        raise SolverError("T_cw: expected at least one camera, got shape (0, 4, 4)")
    if not np.isfinite(T).all():
        raise SolverError(f"T_cw: non-finite entries in poses {np.unique(np.nonzero(~np.isfinite(T))[0])[:10].tolist()}")
    if not np.isfinite(X).all():
        bad = np.unique(np.nonzero(~np.isfinite(X))[0])
        raise SolverError(f"points: non-finite coordinates (points at infinity?) at indices {bad[:10].tolist()}"
                          f"{' ...' if bad.size > 10 else ''}; give finite points or drop them")
    R = T[:, :3, :3]
    orth = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    if (orth > 1e-6).any() or (np.linalg.det(R) < 0).any():
        raise SolverError(f"T_cw: rotations not orthonormal with det +1 at poses {np.nonzero(orth > 1e-6)[0][:10].tolist()}")
    cam = np.asarray(cam_idx).astype(np.int64, copy=False).ravel()
    pt = np.asarray(pt_idx).astype(np.int64, copy=False).ravel()
    uvs = _array(uv, (2,), "uv")
    W = _array(info, (2, 2), "info")
    n_obs = uvs.shape[0]
    for name, arr in (("cam_idx", cam), ("pt_idx", pt), ("info", W)):
        if arr.shape[0] != n_obs:
            raise SolverError(f"{name}: expected {n_obs} entries (one per row of uv), got {arr.shape[0]}")
    if n_obs and (cam.min() < 0 or cam.max() >= T.shape[0]):
        raise SolverError(f"cam_idx: values must lie in [0, {T.shape[0]}), got [{cam.min()}, {cam.max()}]")
    if n_obs and (pt.min() < 0 or pt.max() >= X.shape[0]):
        raise SolverError(f"pt_idx: values must lie in [0, {X.shape[0]}), got [{pt.min()}, {pt.max()}]")
    if not np.isfinite(uvs).all():
        raise SolverError(f"uv: non-finite pixel coordinates at observations {np.nonzero(~np.isfinite(uvs).all(1))[0][:10].tolist()}")
    Kv = as_intrinsics(K)
    if huber is None or not np.isfinite(huber):
        k = np.inf
    elif huber <= 0:
        raise SolverError(f"huber: expected a positive chi^2 threshold (e.g. 5.991) or None, got {huber}")
    else:
        k = float(np.sqrt(huber))
    U, ok = whitening_factors(W)
    bad_info = ~ok
    if bad_info.any() and invalid_info == "raise":
        idx = np.nonzero(bad_info)[0]
        raise SolverError(f"info: {idx.size} information matrices are non-finite, non-symmetric or not positive "
                          f"definite (observations {idx[:10].tolist()}{' ...' if idx.size > 10 else ''}); "
                          "expected SPD 2x2 blocks W = Sigma^-1 in px^-2 (or pass invalid_info='reject')")
    if invalid_info not in ("raise", "reject"):
        raise SolverError(f"invalid_info: expected 'raise' or 'reject', got {invalid_info!r}")
    depth = np.einsum("oj,oj->o", T[cam, 2, :3], X[pt]) + T[cam, 2, 3]
    behind = depth <= MIN_DEPTH
    return Problem(T_cw=T.copy(), points=X.copy(), cam=cam, pt=pt, uv=uvs, U=U, K=Kv,
                   cam_fixed=_index_set(fixed, T.shape[0], "fixed"),
                   pt_fixed=_index_set(fixed_points, X.shape[0], "fixed_points"),
                   valid=ok & ~behind, huber_k=k, bad_info=bad_info, behind=behind)
