"""Levenberg-Marquardt bundle adjustment (`solve_ba`) on whitened, Huber-weighted residuals.

Cost (DESIGN.md): ``E = sum_i rho(e_i)``, ``e_i^2 = r_i^T W_i r_i``, Huber ``rho(e) = e^2/2``
(e <= k), ``k e - k^2/2`` (e > k), ``k^2 = huber``; g2o's chi2 with its Huber kernel is exactly 2 E.
Each iteration linearises (IRLS Huber weights), eliminates the points by the Schur complement and
tries damped steps ``(H + lam diag(H)) d = -g`` (Nielsen's lambda update) until the cost drops.
Pose updates are left-multiplicative on T_cw: ``T <- exp(d) T``, d = (rho, phi), translation first.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from momentba_plugin import checks
from momentba_plugin.ba import fastba
from momentba_plugin.ba import jacobians as jac
from momentba_plugin.ba.problem import MIN_DEPTH, Problem, build_problem
from momentba_plugin.ba.schur import (NormalEquations, ReducedSystem, Structure, assemble_gauss_newton,
                                      damping_diagonals)
from momentba_plugin.errors import SolverError
from momentba_plugin.geometry.lie import se3_exp

log = logging.getLogger(__name__)


@dataclass
class BAResult:
    """Outcome of `solve_ba`. Poses ``T_cw`` (M, 4, 4) and world points (P, 3) are the solution.

    ``inliers`` (O,): observations used at the end with chi^2 = e^2 <= huber and positive depth.
    ``rejected`` (O,): observations removed by the outlier schedule or at the start (invalid
    information, behind the camera). ``pose_cov`` (M, 6, 6): marginal covariance of each pose twist
    (left perturbation, translation first; zeros for fixed poses) when requested and available.
    """

    T_cw: np.ndarray
    points: np.ndarray
    cost_initial: float
    cost_final: float
    iterations: int
    inliers: np.ndarray
    rejected: np.ndarray
    time_s: float
    converged: bool
    status: str
    message: str = ""
    pose_cov: np.ndarray | None = None
    cost_history: list = field(default_factory=list)


@dataclass
class LMSettings:
    """Stopping and damping settings. ``ftol``: stop when the relative cost decrease of an accepted
    step is below it; ``xtol``: stop when |d| <= xtol (|x| + xtol); ``lambda_init``: initial
    lam, relative to diag(H); ``max_tries``: damping increases per iteration; ``robust_hessian``: "exact" or "irls" (see
    `_State.linearize`), used once an accepted step decreased the cost by less than ``exact_switch``
    (relative); before that IRLS."""

    max_iters: int = 50
    ftol: float = 1e-6
    xtol: float = 1e-12
    gtol: float = 1e-10
    lambda_init: float = 1e-5
    max_tries: int = 10
    robust_hessian: str = "exact"
    exact_switch: float = 1e-2


class _State:
    """Current estimate and the free-variable bookkeeping for one set of active observations."""

    def __init__(self, prob: Problem, active: np.ndarray):
        self.prob = prob
        p = prob
        # active observations ordered by point (then camera): point sums need no gather
        idx = np.flatnonzero(active)
        self.active = idx[np.lexsort((p.cam[idx], p.pt[idx]))]
        self.cam, self.pt = p.cam[self.active].astype(np.int64), p.pt[self.active].astype(np.int64)
        self.uv_t, self.U_t = p.uv[self.active].T.copy(), jac.whitening_rows(p.U[self.active])
        # a free camera / point without any active observation is held fixed (nothing constrains it)
        seen_c = np.bincount(self.cam, minlength=len(p.T_cw)) > 0
        seen_p = np.bincount(self.pt, minlength=len(p.points)) > 0
        self.free_cams = np.flatnonzero(~p.cam_fixed & seen_c)
        self.free_pts = np.flatnonzero(~p.pt_fixed & seen_p)
        cid = np.full(len(p.T_cw), -1)
        cid[self.free_cams] = np.arange(self.free_cams.size)
        pid = np.full(len(p.points), -1)
        pid[self.free_pts] = np.arange(self.free_pts.size)
        self.structure = s = Structure.build(cid[self.cam], pid[self.pt], self.free_cams.size, self.free_pts.size)
        self.observations = fastba.Observations(self.cam, self.pt, s.fc, s.fp, s.n_cam, s.n_pt, s.cross.size, self.uv_t,
                                                self.U_t, p.K)  # for the compiled core
        self._at = None  # (T, X, rows, Xc, e) of the last estimate evaluated
        self._errors_at = None  # (T, X, s, depth) of the last estimate evaluated

    def residuals(self, T, X):
        """(pose rows (3, 4, O) of `jac.camera_rows`, Xc (3, O), e (2, O)) at (T, X). The last result
        is kept: LM evaluates a step's cost and then linearises at that same accepted estimate (T and
        X are never modified in place: `apply` returns new arrays)."""
        at = self._at
        if at is not None and at[0] is T and at[1] is X:
            return at[2:]
        rows = jac.camera_rows(T, self.cam)
        Xc = jac.transform_rows(rows, np.take(X.T, self.pt, axis=1))
        e = jac.whitened_residuals(Xc, self.uv_t, self.U_t, self.prob.K)
        self._at = (T, X, rows, Xc, e)
        return rows, Xc, e

    def squared_errors(self, T, X):
        """(s = e^2 (O,), camera-frame depth (O,) m) per active observation at (T, X) (in the compiled
        core where it runs, else from `residuals`); the last result is kept, as `residuals` keeps its."""
        at = self._errors_at
        if at is not None and at[0] is T and at[1] is X:
            return at[2:]
        if fastba.available():
            s, depth = fastba.squared_errors(self.observations, T, X)
        else:
            _, Xc, e = self.residuals(T, X)
            s, depth = (e * e).sum(0), Xc[2]
        self._errors_at = (T, X, s, depth)
        return s, depth

    def evaluate(self, T, X):
        """(cost, s = e^2 per active observation, min depth)."""
        s, depth = self.squared_errors(T, X)
        return float(jac.huber_rho(s, self.prob.huber_k).sum()), s, depth.min(initial=np.inf)

    def linearize(self, T, X, robust_hessian: str = "irls"):
        """Normal equations of the Gauss-Newton model of the Huber cost at (T, X).

        ``robust_hessian="irls"``: Hessian w J^T J (g2o's and Ceres' choice for Huber). ``"exact"``:
        for observations in Huber's linear region the curvature of k|e| along e is zero, so their
        rows are projected onto the direction orthogonal to e, ``w J^T (I - n n^T) J`` (n = e/|e|):
        the exact Hessian of rho(e(x)) up to the residuals' own curvature. The gradient is the same.
        In the compiled core (`fastba.linearize`) where it runs.
        """
        if fastba.available():
            blocks, s, depth = fastba.linearize(self.observations, T, X, self.prob.huber_k, robust_hessian == "exact")
            self._errors_at = (T, X, s, depth)
            return NormalEquations(self.structure, *blocks)
        rows, Xc, e = self.residuals(T, X)
        Jc, Jp = jac.whitened_jacobians(Xc, rows[:, :3], self.U_t, self.prob.K)
        if not np.isfinite(self.prob.huber_k):
            return assemble_gauss_newton(self.structure, Jc, Jp, e)
        s = (e * e).sum(0)
        sw = np.sqrt(jac.huber_weights(s, self.prob.huber_k))
        if not (sw == 1.0).all():  # all 1 (every observation inside Huber's k): nothing to scale
            e, Jc, Jp = e * sw, Jc * sw, Jp * sw
        outside = np.flatnonzero(s > self.prob.huber_k ** 2)
        if robust_hessian != "exact" or not outside.size:
            return assemble_gauss_newton(self.structure, Jc, Jp, e)
        eo = e[:, outside]
        n = eo / np.sqrt(np.maximum((eo * eo).sum(0), 1e-300))   # (2, outside)

        def project(J):
            """J with the rows of the observations outside projected (the others unchanged)."""
            Jo = J[..., outside]
            nJ = n[0] * Jo[0] + n[1] * Jo[1]
            out = J.copy()
            out[..., outside] = Jo - n[:, None, :] * nJ[None]
            return out

        return assemble_gauss_newton(self.structure, Jc, Jp, e, project(Jc), project(Jp))

    def apply(self, T, X, dc, dp):
        T_new, X_new = T.copy(), X.copy()
        if self.free_cams.size:
            T_new[self.free_cams] = se3_exp(dc) @ T[self.free_cams]
        if self.free_pts.size:
            X_new[self.free_pts] = X[self.free_pts] + dp
        return T_new, X_new


def _levenberg_marquardt(state: _State, T, X, cfg: LMSettings, history: list):
    """Minimise the cost of the active observations from (T, X). Returns (T, X, iters, converged, status)."""
    cost, _, _ = state.evaluate(T, X)
    history.append(cost)
    if state.free_cams.size == 0 and state.free_pts.size == 0:
        return T, X, 0, True, "nothing to optimise (all poses and points fixed or unobserved)"
    lam, nu, rel_last = None, 2.0, np.inf
    x_norm = np.sqrt((X[state.free_pts] ** 2).sum() + (T[state.free_cams, :3, 3] ** 2).sum())
    for it in range(1, cfg.max_iters + 1):
        # far from the minimum (large relative decreases) IRLS is the robust model; near it the exact
        # Huber Hessian removes IRLS' linear convergence
        near = rel_last < cfg.exact_switch
        ne = state.linearize(T, X, cfg.robust_hessian if near else "irls")
        g = np.concatenate([ne.gc.ravel(), ne.gp.ravel()])
        if np.abs(g).max(initial=0.0) <= cfg.gtol * max(cost, 1e-300):
            return T, X, it - 1, True, "gradient below tolerance"
        if lam is None:
            lam = cfg.lambda_init  # relative to diag(H) (Marquardt scaling)
        for _ in range(cfg.max_tries):
            try:
                system = ReducedSystem(ne, lam)
                dc, dp = system.solve(-ne.gc, -ne.gp)
            except np.linalg.LinAlgError:
                lam, nu = lam * nu, nu * 2.0
                continue
            d = np.concatenate([dc.ravel(), dp.ravel()])
            if np.linalg.norm(d) <= cfg.xtol * (x_norm + cfg.xtol):
                return T, X, it, True, "step below tolerance"
            T_new, X_new = state.apply(T, X, dc, dp)
            new_cost, _, min_depth = state.evaluate(T_new, X_new)
            Dc, Dp = damping_diagonals(ne)
            D = np.concatenate([Dc.ravel(), Dp.ravel()])
            predicted = 0.5 * float(d @ (lam * D * d - g))
            if min_depth > MIN_DEPTH and np.isfinite(new_cost) and new_cost < cost and predicted > 0:
                rho = (cost - new_cost) / predicted
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                rel = rel_last = (cost - new_cost) / max(cost, 1e-300)
                T, X, cost = T_new, X_new, new_cost
                history.append(cost)
                x_norm = np.sqrt((X[state.free_pts] ** 2).sum() + (T[state.free_cams, :3, 3] ** 2).sum())
                if rel < cfg.ftol:
                    return T, X, it, True, "relative cost decrease below tolerance"
                break
            lam, nu = lam * nu, nu * 2.0
        else:
            return T, X, it, True, "no damped step decreases the cost (at a minimum to machine precision)"
    return T, X, cfg.max_iters, False, f"stopped at max_iters={cfg.max_iters}"


def _classify(prob: Problem, state: _State, T, X, threshold: float) -> np.ndarray:
    """(O,) True for active observations with e^2 <= threshold and positive depth."""
    s, depth = state.squared_errors(T, X)
    good = np.zeros(len(prob.cam), dtype=bool)
    good[state.active] = (s <= threshold) & (depth > MIN_DEPTH)
    return good


def pose_covariances(state: _State, T, X) -> np.ndarray:
    """Marginal 6x6 covariances of all poses (zeros for fixed) from the undamped GN Hessian at (T, X).

    Raises SolverError when the Hessian is singular (gauge not fixed, unconstrained points).
    """
    ne = state.linearize(T, X)
    try:
        system = ReducedSystem(ne, 0.0)
    except np.linalg.LinAlgError:
        raise SolverError("pose covariance: the Gauss-Newton Hessian is singular (is the gauge fixed? monocular "
                          "BA needs two fixed poses or a fixed pose and scale)") from None
    if system.singular_points.any():
        raise SolverError(f"pose covariance: {int(system.singular_points.sum())} points are unconstrained "
                          "(seen once or with no parallax); fix or drop them")
    cov = np.zeros((len(T), 6, 6))
    cov[state.free_cams] = system.camera_covariances()
    return cov


def solve_ba(T_cw, points, cam_idx, pt_idx, uv, info, K, *, fixed=(0,), fixed_points=None, huber=5.991,
             max_iters=50, reject_outliers=False, compute_covariance=False, invalid_info="raise",
             ftol=1e-6, xtol=1e-12, gtol=1e-10, lambda_init=1e-5, robust_hessian="exact") -> BAResult:
    """Bundle adjustment of poses ``T_cw`` (M, 4, 4) and world points (P, 3), float64.

    Stops when an accepted step lowers the cost by less than ``ftol`` (relative; 1e-6 as Ceres'
    function tolerance), the step is below ``xtol``, the largest gradient entry is below ``gtol``
    times the cost, or after ``max_iters`` iterations.

    Observations: ``cam_idx``/``pt_idx`` (O,), undistorted pixels ``uv`` (O, 2), information
    ``info`` (O, 2, 2) = Sigma^-1 (px^-2); ``K`` = (fx, fy, cx, cy). ``fixed`` pose indices (gauge;
    monocular BA needs two, or one plus scale), ``fixed_points`` optional. ``huber`` is the chi^2
    threshold k^2 (None: plain least squares). ``reject_outliers``: ORB-SLAM's schedule (optimise,
    drop observations with chi^2 > huber or negative depth, optimise again). Observations behind a
    camera at the start, and with ``invalid_info='reject'`` those with unusable information, are
    rejected (flagged in ``rejected``); otherwise bad information raises SolverError.
    """
    t0 = time.perf_counter()
    prob = build_problem(T_cw, points, cam_idx, pt_idx, uv, info, K, fixed=fixed, fixed_points=fixed_points,
                         huber=huber, invalid_info=invalid_info)
    if robust_hessian not in ("exact", "irls"):
        raise SolverError(f"robust_hessian: expected 'exact' or 'irls', got {robust_hessian!r}")
    tol = {name: checks.number(value, name, error=SolverError, minimum=0.0)
           for name, value in (("ftol", ftol), ("xtol", xtol), ("gtol", gtol))}
    cfg = LMSettings(max_iters=checks.integer(max_iters, "max_iters", error=SolverError), **tol,
                     lambda_init=checks.number(lambda_init, "lambda_init", error=SolverError, minimum=0.0, strict=True),
                     robust_hessian=robust_hessian)
    notes = []
    if prob.behind.any():
        notes.append(f"{int(prob.behind.sum())} observations behind the camera rejected")
    if prob.bad_info.any():
        notes.append(f"{int(prob.bad_info.sum())} observations with invalid information rejected")
    active = prob.valid.copy()
    state = _State(prob, active)
    history: list = []
    T, X = prob.T_cw, prob.points
    cost0, _, _ = state.evaluate(T, X)
    T, X, iters, converged, status = _levenberg_marquardt(state, T, X, cfg, history)
    chi2 = huber if (huber is not None and np.isfinite(huber)) else np.inf
    if reject_outliers:
        keep = _classify(prob, state, T, X, chi2)
        n_out = int(active.sum() - keep.sum())
        notes.append(f"{n_out} outliers rejected (chi2 > {chi2:g} or depth <= 0)")
        if n_out:
            active = keep
            state = _State(prob, active)
            T, X, iters2, converged, status = _levenberg_marquardt(state, T, X, cfg, history)
            iters += iters2
    inliers = _classify(prob, state, T, X, chi2)
    cost_final, _, _ = state.evaluate(T, X)
    cov = None
    if compute_covariance:
        try:
            cov = pose_covariances(state, T, X)
        except SolverError as exc:
            notes.append(str(exc))
    unseen = int((~prob.cam_fixed).sum() - state.free_cams.size)
    if unseen:
        notes.append(f"{unseen} free poses without usable observations kept fixed")
    if not converged:
        # a fixed iteration budget (ORB-SLAM-style local BA) ends here by design: the result's
        # `converged` and `status` carry it, the log only at debug level
        log.debug("solve_ba: %s", status)
    if not (np.isfinite(T).all() and np.isfinite(X).all()):   # never returned silently (not seen in any test)
        raise SolverError(f"solve_ba: the solution is not finite ({status}); the problem is degenerate")
    return BAResult(T_cw=T, points=X, cost_initial=cost0, cost_final=cost_final, iterations=iters, inliers=inliers,
                    rejected=~active, time_s=time.perf_counter() - t0, converged=converged, status=status,
                    message="; ".join(notes), pose_cov=cov, cost_history=history)


def ba_cost(T_cw, points, cam_idx, pt_idx, uv, info, K, *, huber=5.991) -> float:
    """The cost E of DESIGN.md over all observations (raises SolverError on invalid input or
    observations behind a camera, which have no defined cost)."""
    prob = build_problem(T_cw, points, cam_idx, pt_idx, uv, info, K, fixed=(), huber=huber)
    if prob.behind.any():
        raise SolverError(f"ba_cost: {int(prob.behind.sum())} observations are behind their camera")
    return jac.cost(prob.T_cw, prob.points, prob.cam, prob.pt, prob.uv, prob.U, prob.K, prob.huber_k)
