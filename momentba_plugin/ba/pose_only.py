"""Pose-only optimisation for tracking (`solve_pose`), the equivalent of ORB-SLAM's PoseOptimization.

One ``T_cw`` (world -> camera) against fixed world points with the same whitened, Huber-weighted
residuals as the BA. Schedule: ``rounds`` rounds of ``iters_per_round`` LM iterations, each round
starting from the initial pose on the current inliers; after each round every observation (outliers
too) is re-classified by chi^2 = e^2 <= huber and positive depth; the robust kernel is dropped for
the last two rounds (as ORB-SLAM does from round 3 on).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from momentba_plugin import checks
from momentba_plugin.ba import fastba
from momentba_plugin.ba import jacobians as jac
from momentba_plugin.ba.problem import MIN_DEPTH, build_problem
from momentba_plugin.errors import SolverError
from momentba_plugin.geometry.lie import se3_exp

#: ORB-SLAM stops the schedule when fewer inliers than this remain.
MIN_INLIERS = 10


@dataclass
class PoseResult:
    """``T_cw`` (4, 4) solution; ``inliers`` (N,) after the last round; ``cost`` the Huber cost over
    the inliers (DESIGN.md convention); ``cov`` (6, 6) covariance of the left twist (or None)."""

    T_cw: np.ndarray
    inliers: np.ndarray
    cost: float
    iterations: int
    n_inliers: int
    time_s: float
    message: str = ""
    cov: np.ndarray | None = None


class _Observations:
    """The observations of one LM round: world points ``Xw`` (n, 3) m, pixels ``uv_t`` (2, n),
    whitening rows ``U_t`` (3, n), ``K`` = (fx, fy, cx, cy); for the compiled core (``compiled``)
    each one sees pose 0 (free) and a fixed point."""

    def __init__(self, Xw: np.ndarray, uv_t: np.ndarray, U_t: np.ndarray, K: np.ndarray):
        self.Xw, self.Xw_t, self.uv_t, self.U_t, self.K = Xw, Xw.T, uv_t, U_t, K
        n = len(Xw)
        self.compiled = fastba.Observations(np.zeros(n), np.arange(n), np.zeros(n), np.full(n, -1), 1, 0, 0, uv_t, U_t,
                                            K)


def _linear_system(T, obs: _Observations, k):
    """(H (6, 6), g (6,), cost, min depth) of the IRLS-weighted Gauss-Newton model over the
    observations (in the BA's compiled core, `fastba`, where it runs)."""
    if fastba.available():
        (H, g, _, _, _), s, depth = fastba.linearize(obs.compiled, T[None], obs.Xw, k, False)
        return H[0], g[0], float(jac.huber_rho(s, k).sum()), depth.min(initial=np.inf)
    Xc = T[:3, :3] @ obs.Xw_t + T[:3, 3:4]
    e = jac.whitened_residuals(Xc, obs.uv_t, obs.U_t, obs.K)
    s = (e * e).sum(0)
    Jc = jac.whitened_pose_jacobian(Xc, obs.U_t, obs.K)
    sw = np.sqrt(jac.huber_weights(s, k))
    A = (Jc * sw).transpose(1, 0, 2).reshape(6, -1)
    return A @ A.T, A @ (e * sw).ravel(), float(jac.huber_rho(s, k).sum()), Xc[2].min(initial=np.inf)


def _chi2_and_depth(T, Xw_t, uv_t, U_t, K):
    Xc = T[:3, :3] @ Xw_t + T[:3, 3:4]
    e = jac.whitened_residuals(Xc, uv_t, U_t, K)
    return (e * e).sum(0), Xc[2]


def _lm(T, obs: _Observations, k, iters):
    """At most ``iters`` LM iterations on the 6-dof pose; returns (T, iterations done). In the BA's
    compiled core (`fastba.pose_lm`, the same loop in C) where it runs."""
    if fastba.available():
        return fastba.pose_lm(obs.compiled, obs.Xw, T, k, iters, MIN_DEPTH)
    lam = 1e-5
    H, g, cost, _ = _linear_system(T, obs, k)
    for it in range(1, iters + 1):
        D = np.clip(np.diag(H), 1e-6, 1e32)
        for _ in range(10):
            try:
                d = np.linalg.solve(H + lam * np.diag(D), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            T_new = se3_exp(d) @ T
            H_new, g_new, cost_new, depth = _linear_system(T_new, obs, k)
            if depth > MIN_DEPTH and cost_new < cost:
                T, H, g, lam = T_new, H_new, g_new, max(lam / 3.0, 1e-12)
                rel = (cost - cost_new) / max(cost, 1e-300)
                cost = cost_new
                if rel < 1e-10 or np.linalg.norm(d) < 1e-12:
                    return T, it
                break
            lam *= 10.0
        else:
            return T, it
    return T, iters


def solve_pose(T_cw, points_w, uv, info, K, *, huber=5.991, rounds=4, iters_per_round=10,
               invalid_info="raise", compute_covariance=False) -> PoseResult:
    """Optimise one pose ``T_cw`` (4, 4) against world points (N, 3) seen at undistorted pixels
    ``uv`` (N, 2) with information ``info`` (N, 2, 2) = Sigma^-1; ``K`` = (fx, fy, cx, cy).

    Returns a `PoseResult`; with fewer than 3 usable observations a SolverError (6 unknowns).
    """
    t0 = time.perf_counter()
    T0 = checks.as_real(T_cw, "T_cw", error=SolverError)
    if T0.shape != (4, 4):
        raise SolverError(f"T_cw: expected one 4x4 pose, got shape {T0.shape}")
    rounds = checks.integer(rounds, "rounds", error=SolverError, minimum=1)
    iters_per_round = checks.integer(iters_per_round, "iters_per_round", error=SolverError, minimum=1)
    uv = checks.real_array(uv, "uv", (2,), error=SolverError, item="observations", what="undistorted px, u = column")
    n = len(uv)
    points_w = checks.real_array(points_w, "points_w", (3,), error=SolverError, item="points",
                                 what="world frame, m, one per row of uv")
    if len(points_w) != n:
        raise SolverError(f"points_w: expected one point per observation ({n} rows, as uv), got {len(points_w)}")
    prob = build_problem(T0[None], points_w, np.zeros(n, dtype=np.int64), np.arange(n), uv, info, K,
                         fixed=(), huber=huber, invalid_info=invalid_info)
    usable = prob.valid
    if usable.sum() < 3:
        raise SolverError(f"solve_pose: {int(usable.sum())} usable observations (valid information, in front of "
                          "the camera); at least 3 are needed for 6 pose unknowns")
    threshold = huber if (huber is not None and np.isfinite(huber)) else np.inf
    Xw_t, uv_t, U_t, Kv = prob.points.T, prob.uv.T, jac.whitening_rows(prob.U), prob.K
    inliers = usable.copy()
    T, total = T0.copy(), 0
    for r in range(rounds):
        k = prob.huber_k if r < 2 else np.inf
        sel = np.flatnonzero(inliers)
        T, it = _lm(T0.copy(), _Observations(prob.points[sel], uv_t[:, sel], U_t[:, sel], Kv), k, iters_per_round)
        total += it
        chi2, depth = _chi2_and_depth(T, Xw_t, uv_t, U_t, Kv)
        inliers = usable & (chi2 <= threshold) & (depth > MIN_DEPTH)
        if inliers.sum() < MIN_INLIERS:
            break
    sel = np.flatnonzero(inliers)
    cov = None
    msg = f"{int(usable.sum() - inliers.sum())} of {int(usable.sum())} usable observations are outliers"
    if sel.size:
        H, _, cost, _ = _linear_system(T, _Observations(prob.points[sel], uv_t[:, sel], U_t[:, sel], Kv), prob.huber_k)
        if compute_covariance:
            try:
                cov = np.linalg.inv(np.linalg.cholesky(H)).T @ np.linalg.inv(np.linalg.cholesky(H))
            except np.linalg.LinAlgError:
                msg += "; pose Hessian singular, no covariance"
    else:
        cost = 0.0
        msg += "; no inliers left"
    if not np.isfinite(T).all():   # never returned silently (not seen in any test)
        raise SolverError("solve_pose: the solution is not finite; the observations are degenerate")
    return PoseResult(T_cw=T, inliers=inliers, cost=cost, iterations=total, n_inliers=int(inliers.sum()),
                      time_s=time.perf_counter() - t0, message=msg, cov=cov)
