"""Validation and internal layout of a bundle-adjustment problem.

Frames: poses are ``T_cw`` (world -> camera, 4x4), points are in the world frame (metres),
observations are undistorted pixels (u = column, v = row) with information ``W = Sigma^-1`` in
px^-2. Every check raises `SolverError` naming the argument and what was expected.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from momentba_plugin import checks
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


def _info_problems(W: np.ndarray, bad: np.ndarray) -> str:
    """What is wrong with the rejected 2x2 blocks, per kind: 'NaN or inf at observations [..]; ...'."""
    Wb = W[bad]
    finite = np.isfinite(Wb).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        symmetric = finite & (np.abs(Wb[:, 0, 1] - Wb[:, 1, 0]) <= 1e-9 * np.abs(Wb).sum(axis=(1, 2)))
    rows = np.flatnonzero(bad)
    parts = [(~finite, "NaN or inf"), (finite & ~symmetric, "not symmetric"), (symmetric, "not positive definite")]
    return "; ".join(f"{text} at observations {checks.row_list(np.isin(np.arange(len(W)), rows[m]))}"
                     for m, text in parts if m.any())


def as_intrinsics(K) -> np.ndarray:
    """(fx, fy, cx, cy) as float64; accepts a 4-sequence or a 3x3 camera matrix."""
    K = checks.as_real(K, "K", error=SolverError)
    if K.shape == (3, 3):
        K = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    if K.shape != (4,) or not np.isfinite(K).all() or K[0] <= 0 or K[1] <= 0:
        raise SolverError(f"K: expected (fx, fy, cx, cy) with fx, fy > 0 (or a 3x3 matrix), got {np.asarray(K).tolist()}")
    return K


def _index_set(values, n: int, name: str) -> np.ndarray:
    """Boolean mask of length n from a sequence of indices or a bool mask (None = empty)."""
    mask = np.zeros(n, dtype=bool)
    if values is None:
        return mask
    idx = np.asarray(list(values) if isinstance(values, range) else values)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise SolverError(f"{name}: boolean mask must have shape ({n},), got {idx.shape}")
        return idx.copy()
    mask[checks.index_array(np.atleast_1d(idx), name, n, error=SolverError)] = True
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


def build_problem(T_cw, points, cam_idx, pt_idx, uv, info, K, *, fixed=(0,), fixed_points=None,
                  huber=5.991, invalid_info="raise") -> Problem:
    """Check every input and return a `Problem`.

    ``invalid_info``: "raise" (SolverError naming the observations) or "reject" (flag them as
    outliers). Observations behind a camera at the start are always rejected (flagged), not raised.
    ``huber`` is the threshold on e^2 (px^2 after whitening, chi^2 units); None or inf disables it.
    """
    T = checks.rigid_transforms(T_cw, "T_cw", error=SolverError)
    if T.shape[0] == 0:
        raise SolverError("T_cw: expected at least one camera, got shape (0, 4, 4)")
    X = checks.real_array(points, "points", (3,), error=SolverError, item="points",
                           what="world frame, m; points at infinity cannot be used")
    uvs = checks.real_array(uv, "uv", (2,), error=SolverError, item="observations", what="undistorted px, u = column")
    n_obs = uvs.shape[0]
    cam = checks.index_array(cam_idx, "cam_idx", T.shape[0], error=SolverError, n=n_obs)
    pt = checks.index_array(pt_idx, "pt_idx", X.shape[0], error=SolverError, n=n_obs)
    W = checks.real_array(info, "info", (2, 2), error=SolverError, n=n_obs, finite=False)   # NaN: see below
    Kv = as_intrinsics(K)
    if huber is None:
        k = np.inf
    else:
        k = float(np.sqrt(checks.number(huber, "huber (a chi^2 threshold such as 5.991, or None)", error=SolverError,
                                        minimum=0.0, strict=True, allow_inf=True)))
    U, ok = whitening_factors(W)
    bad_info = ~ok
    if invalid_info not in ("raise", "reject"):
        raise SolverError(f"invalid_info: expected 'raise' or 'reject', got {invalid_info!r}")
    if bad_info.any() and invalid_info == "raise":
        raise SolverError(f"info: {int(bad_info.sum())} of {n_obs} information matrices are unusable "
                          f"({_info_problems(W, bad_info)}); "
                          "expected symmetric positive definite 2x2 blocks W = Sigma^-1 in px^-2 "
                          "(or pass invalid_info='reject' to drop those observations)")
    depth = np.einsum("oj,oj->o", T[cam, 2, :3], X[pt]) + T[cam, 2, 3]
    behind = depth <= MIN_DEPTH
    return Problem(T_cw=T.copy(), points=X.copy(), cam=cam, pt=pt, uv=uvs, U=U, K=Kv,
                   cam_fixed=_index_set(fixed, T.shape[0], "fixed"),
                   pt_fixed=_index_set(fixed_points, X.shape[0], "fixed_points"),
                   valid=ok & ~behind, huber_k=k, bad_info=bad_info, behind=behind)
