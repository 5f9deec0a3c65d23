"""`ba_layer`: bundle adjustment as a torch layer, differentiable in (uv, info) by the implicit
function theorem.

Forward: `solve_ba` in numpy float64, no graph. The solution is ``X* = (exp(delta*) T, P*)``; at
the solution the gradient of E in the left-twist chart vanishes, ``grad_X E(X*, theta) = 0``, so

    dL/dtheta = -v^T d(grad_X E)/dtheta,   with   H v = dL/dX*,

H the Hessian of E at X* (for weak points see below) -- by default the exact one (per-observation
9x9 blocks from torch.func, residual curvature and Huber rho'' included); ``hessian="gauss_newton"``
uses the IRLS-weighted J^T W J instead, which is exact only at zero residual (about 4% gradient
error at typical pixel noise on the test problems) -- solved through the same Schur structure as
the forward with no damping. ``v^T grad_X E`` is linear in v and, since the Jacobian of the residuals does not depend
on (uv, info), it is ``sum_i w_i r_i^T W_i (J_i v)``: one scalar on a small torch graph, one
backward call. A returned pose ``T = exp(delta) T*`` gives ``dL/ddelta`` from ``A = dL/dT T*^T``:
rho = A[:3, 3], phi = (A21 - A12, A02 - A20, A10 - A01).

Weak points. A point seen by one camera, or whose rays are (numerically) parallel, has a singular
3x3 block: it can slide along its ray without changing the cost, so H is singular and the IFT does
not hold for it. Such points (an eigenvalue of the block <= POINT_RTOL x its largest) are found at
the solution and their weak directions are held fixed: each point block is inverted on its strong
eigen-directions only (`schur.truncated_point_factors`), which is the exact IFT of the problem with
those directions frozen. The forward does not move them either (zero or below-rounding curvature), so
the gradient of every pose and every other point is the exact derivative of the solve (checked
against central differences through the full solve); a weak point's own output passes gradient along
its strong directions only. They are listed in `BALayerReport.weak_points` with the reason.
"""
from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from momentba_plugin import checks
from momentba_plugin.ba import jacobians as jac
from momentba_plugin.ba.lm import BAResult, _State, solve_ba
from momentba_plugin.ba.problem import build_problem
from momentba_plugin.ba.schur import ReducedSystem, assemble, truncated_point_factors
from momentba_plugin.errors import SolverError

log = logging.getLogger(__name__)


#: A free point is *weak* when an eigenvalue of its 3x3 Hessian block at the solution is at most
#: POINT_RTOL times the block's largest (a dimensionless ratio: every coordinate is in metres). Its
#: weak directions (along the ray for a point seen by one camera or without parallax) are held at the
#: solution in the implicit system. Why 1e-10: float64 rounding of a block summed over O observations
#: puts a relative error of about O * 1.1e-16 / ratio on the inverse of the smallest eigenvalue, 1e-5 at
#: 1e-10 for O = 100; measured (tests/test_ba_implicit.py windows): ordinary points 1e-6 .. 1e-5, far
#: points whose depth the pixel noise still fixes 2e-8 .. 4e-7, a point seen once 1e-16, a point at
#: 2.8e-7 deg parallax 7e-14 -- the threshold lies two decades from both groups.
POINT_RTOL = 1e-10


class BAGradientWarning(UserWarning):
    """The implicit gradient of `ba_layer` could not be trusted (it is returned as zeros)."""


@dataclass
class BALayerReport:
    """Filled by `ba_layer` (pass one as ``report=``): the forward `BAResult`, and after backward
    whether the gradient is trustworthy (``backward_ok``), the condition estimate of the reduced
    camera system, and messages about what went wrong.

    ``weak_points`` (K,) point indices left out of the implicit system along their weak directions
    (see the module docstring), ``weak_reasons`` (K,) why ("seen by one camera" or "parallax X deg
    over N cameras", the largest angle between its rays), ``weak_eig_ratio`` (K,) the smallest over the
    largest eigenvalue of the point's Hessian block (<= POINT_RTOL)."""

    forward: BAResult | None = None
    backward_ok: bool | None = None
    condition: float | None = None
    messages: list = field(default_factory=list)
    weak_points: np.ndarray | None = None
    weak_reasons: list = field(default_factory=list)
    weak_eig_ratio: np.ndarray | None = None


def twist_gradient(grad_T: np.ndarray, T: np.ndarray) -> np.ndarray:
    """dL/ddelta (N, 6) for poses ``exp(delta) T`` at delta = 0 from dL/dT (N, 4, 4)."""
    A = grad_T @ np.swapaxes(T, 1, 2)
    return np.column_stack([A[:, 0, 3], A[:, 1, 3], A[:, 2, 3], A[:, 2, 1] - A[:, 1, 2],
                            A[:, 0, 2] - A[:, 2, 0], A[:, 1, 0] - A[:, 0, 1]])


def _exact_blocks(state: _State, T, X):
    """Per-observation exact Hessian blocks of rho(e^2) in the (left twist, point) chart, observation
    axis last: Hcc (6, 6, O), Hcp (6, 3, O), Hpp (3, 3, O), and zero gradients (unused)."""
    from momentba_plugin.geometry.lie_torch import hat

    K = torch.as_tensor(state.prob.K)
    k = state.prob.huber_k
    Tt = torch.as_tensor(T[state.cam])
    Xt = torch.as_tensor(X[state.pt])
    uv = torch.as_tensor(state.uv_t.T)
    U = torch.as_tensor(state.U_t.T)

    def rho_of(d, Ti, Xi, uvi, Ui):
        Xc = Ti[:3, :3] @ (Xi + d[6:]) + Ti[:3, 3]
        rho, phi = d[:3], d[3:6]
        Phi = hat(phi)
        # exp(delta) to second order (exact Hessian at delta = 0): Xc + (phi x Xc + rho) + 1/2 (...)
        first = Phi @ Xc + rho
        Xc2 = Xc + first + 0.5 * (Phi @ first)
        u = K[0] * Xc2[0] / Xc2[2] + K[2]
        v = K[1] * Xc2[1] / Xc2[2] + K[3]
        r0, r1 = uvi[0] - u, uvi[1] - v
        e0, e1 = Ui[0] * r0 + Ui[1] * r1, Ui[2] * r1
        s = e0 * e0 + e1 * e1
        if not np.isfinite(k):
            return 0.5 * s
        e = torch.sqrt(torch.where(s > k * k, s, torch.full_like(s, k * k)))  # finite in both branches
        return torch.where(s <= k * k, 0.5 * s, k * e - 0.5 * k * k)

    d0 = torch.zeros(len(state.cam), 9, dtype=torch.float64)
    H = torch.func.vmap(torch.func.hessian(rho_of))(d0, Tt, Xt, uv, U).numpy()   # (O, 9, 9)
    Ht = H.transpose(1, 2, 0)
    zeros = np.zeros((6, len(state.cam))), np.zeros((3, len(state.cam)))
    return Ht[:6, :6], Ht[:6, 6:], Ht[6:, 6:], zeros[0], zeros[1]


def _directional_residuals(state: _State, T, X, vc_all, vp_all) -> np.ndarray:
    """dr_i = (d r_i / dX) v, (O, 2), for per-camera twists vc_all (M, 6), per-point vp_all (P, 3)."""
    fx, fy = state.prob.K[:2]
    Xc = jac.camera_points(T, X, state.cam, state.pt)                 # (3, O)
    vc, vp = vc_all[state.cam].T, vp_all[state.pt].T                 # (6, O), (3, O)
    R = T[state.cam, :3, :3]
    dXc = vc[:3] + np.cross(vc[3:].T, Xc.T).T + np.einsum("oij,jo->io", R, vp)
    x, y, z = Xc
    du = fx * (dXc[0] / z - x * dXc[2] / z ** 2)
    dv = fy * (dXc[1] / z - y * dXc[2] / z ** 2)
    return -np.column_stack([du, dv])


class _ImplicitBA(torch.autograd.Function):
    @staticmethod
    def forward(ctx, uv, info, spec):
        res = solve_ba(spec["T_cw"], spec["points"], spec["cam"], spec["pt"], uv.detach().cpu().numpy(),
                       info.detach().cpu().numpy(), spec["K"], **spec["options"])
        spec["report"].forward = res
        if not res.converged:
            _trouble(spec, f"forward did not converge ({res.status})", forward=True)
        ctx.spec, ctx.res = spec, res
        ctx.save_for_backward(uv, info)
        return (torch.as_tensor(res.T_cw, dtype=uv.dtype, device=uv.device),
                torch.as_tensor(res.points, dtype=uv.dtype, device=uv.device))

    @staticmethod
    def backward(ctx, grad_T, grad_P):
        uv, info = ctx.saved_tensors
        spec, res = ctx.spec, ctx.res
        zero = (torch.zeros_like(uv), torch.zeros_like(info), None)
        if spec["report"].backward_ok is False and spec["refuse_nonconverged"]:
            return zero
        opts = spec["options"]
        prob = build_problem(res.T_cw, res.points, spec["cam"], spec["pt"], uv.detach().cpu().numpy(),
                             info.detach().cpu().numpy(), spec["K"], fixed=opts["fixed"],
                             fixed_points=opts["fixed_points"], huber=opts["huber"], invalid_info=opts["invalid_info"])
        state = _State(prob, ~res.rejected & prob.valid)
        T, X = res.T_cw, res.points
        if state.free_cams.size == 0 and state.free_pts.size == 0:   # nothing the observations move
            spec["report"].backward_ok, spec["report"].weak_points = True, np.zeros(0, dtype=np.int64)
            return zero
        gT = np.zeros_like(T) if grad_T is None else grad_T.detach().cpu().double().numpy()
        gP = np.zeros_like(X) if grad_P is None else grad_P.detach().cpu().double().numpy()
        bc = twist_gradient(gT[state.free_cams], T[state.free_cams])
        bp = gP[state.free_pts]
        if spec["hessian"] == "exact":
            ne = assemble(state.structure, *_exact_blocks(state, T, X))
        else:
            ne = state.linearize(T, X)
        M, held, eig = truncated_point_factors(ne.Hpp, spec["point_rtol"])
        _report_weak_points(spec["report"], state, T, X, held, eig)
        try:
            system = ReducedSystem(ne, 0.0, point_factors=M)
            cond = system.condition_estimate()
        except np.linalg.LinAlgError:
            system, cond = None, np.inf
        spec["report"].condition = cond
        if system is None or not np.isfinite(cond) or cond > spec["max_condition"]:
            _trouble(spec, f"Hessian at the solution is singular or ill-conditioned (condition {cond:.3g} > "
                           f"{spec['max_condition']:.3g}); is the gauge fixed (two poses for monocular BA)?")
            return zero
        vc, vp = system.solve(bc, bp)
        vc_all, vp_all = np.zeros((len(T), 6)), np.zeros((len(X), 3))
        vc_all[state.free_cams], vp_all[state.free_pts] = vc, vp
        if not (np.isfinite(vc).all() and np.isfinite(vp).all()):
            _trouble(spec, "adjoint solve produced non-finite values")
            return zero
        dr = torch.as_tensor(_directional_residuals(state, T, X, vc_all, vp_all), dtype=torch.float64)
        pi = torch.as_tensor(state.uv_t.T - _residuals(state, T, X), dtype=torch.float64)
        idx = torch.as_tensor(state.active)
        with torch.enable_grad():
            uv_g = uv.detach().double().requires_grad_(True)
            info_g = info.detach().double().requires_grad_(True)
            r = uv_g[idx] - pi
            W = 0.5 * (info_g[idx] + info_g[idx].transpose(1, 2))
            s = torch.einsum("oi,oij,oj->o", r, W, r)
            k = prob.huber_k
            if np.isfinite(k):   # IRLS weight 2 rho'(s): 1 inside, k / e outside (finite in both branches)
                w = torch.where(s <= k * k, torch.ones_like(s), k / torch.sqrt(s.clamp_min(k * k)))
            else:
                w = torch.ones_like(s)
            value = (w * torch.einsum("oi,oij,oj->o", r, W, dr)).sum()
            g_uv, g_info = torch.autograd.grad(value, (uv_g, info_g))
        spec["report"].backward_ok = True
        return (-g_uv).to(uv.dtype), (-g_info).to(info.dtype), None


def _report_weak_points(report, state: _State, T, X, held, eig):
    """Fill report.weak_points / weak_reasons / weak_eig_ratio for the free points with held directions."""
    weak = np.flatnonzero(held > 0)
    pts = state.free_pts[weak]
    report.weak_points = pts
    report.weak_eig_ratio = eig[weak, 0] / np.maximum(eig[weak, 2], 1e-300)
    centres = -np.einsum("mji,mj->mi", T[:, :3, :3], T[:, :3, 3])      # camera centres, world frame
    starts, ends = np.searchsorted(state.pt, pts), np.searchsorted(state.pt, pts, side="right")
    reasons = []
    for p, a, b in zip(pts, starts, ends):      # a loop over the weak points only (state.pt is sorted)
        cams = np.unique(state.cam[a:b])
        if cams.size == 1:
            reasons.append("seen by one camera")
            continue
        rays = X[p] - centres[cams]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        chord = np.linalg.norm(rays[:, None] - rays[None], axis=2).max()    # 2 sin(angle / 2), exact near 0
        parallax = np.degrees(2.0 * np.arcsin(min(chord / 2.0, 1.0)))
        reasons.append(f"parallax {parallax:.3g} deg over {cams.size} cameras")
    report.weak_reasons = reasons
    if pts.size:
        report.messages.append(f"{pts.size} weak points (ill-determined directions held at the solution): "
                               + ", ".join(f"{p} ({r})" for p, r in list(zip(pts.tolist(), reasons))[:10])
                               + (" ..." if pts.size > 10 else ""))


def _residuals(state: _State, T, X) -> np.ndarray:
    """Unwhitened residuals r = uv - pi (O, 2) of the active observations."""
    fx, fy, cx, cy = state.prob.K
    Xc = jac.camera_points(T, X, state.cam, state.pt)
    return state.uv_t.T - np.column_stack([fx * Xc[0] / Xc[2] + cx, fy * Xc[1] / Xc[2] + cy])


def _trouble(spec, message: str, forward: bool = False):
    """Record a problem; raise in strict mode, warn otherwise (gradients are then zeros, never NaN)."""
    rep = spec["report"]
    rep.messages.append(message)
    if not forward or spec["refuse_nonconverged"]:
        rep.backward_ok = False
    if spec["strict"]:
        raise SolverError(f"ba_layer: {message}")
    warnings.warn(f"ba_layer: {message}", BAGradientWarning, stacklevel=3)
    log.warning("ba_layer: %s", message)


def ba_layer(T_cw, points, cam_idx, pt_idx, uv, info, K, *, fixed=(0, 1), fixed_points=None, huber=5.991,
             max_iters=100, reject_outliers=False, hessian="exact", strict=False, report=None,
             max_condition=1e12, refuse_nonconverged=True, ftol=1e-12, point_rtol=POINT_RTOL):
    """BA on torch tensors; returns (T_cw (M, 4, 4), points (P, 3)) differentiable in ``uv`` (O, 2)
    and ``info`` (O, 2, 2) by implicit differentiation (see the module docstring).

    The start ``T_cw``/``points`` is not differentiated (the optimum does not depend on it). ``fixed``
    defaults to two poses: monocular BA has a 7-dof gauge. Weak points (seen once, no parallax: an
    eigenvalue of their Hessian block <= ``point_rtol`` x the largest) are held along their weak
    directions and listed in ``report.weak_points``; the gradient of the rest stays exact. Problems
    (non-converged forward, singular or ill-conditioned reduced camera system, non-finite values)
    raise SolverError when ``strict``, else warn (`BAGradientWarning`), give zero gradients and are
    recorded in ``report`` (a `BALayerReport`).
    ``hessian``: "exact" (default) or "gauss_newton" (IRLS-weighted J^T W J, exact at zero residual).
    """
    if hessian not in ("gauss_newton", "exact"):
        raise SolverError(f"hessian: expected 'gauss_newton' or 'exact', got {hessian!r}")
    point_rtol = checks.number(point_rtol, "point_rtol", error=SolverError, minimum=0.0, maximum=1.0)
    max_condition = checks.number(max_condition, "max_condition", error=SolverError, minimum=1.0, allow_inf=True)
    if report is not None and not isinstance(report, BALayerReport):
        raise SolverError(f"report: expected a BALayerReport or None, got {type(report).__name__}")
    # dtype and shape here (tensors are kept for autograd); values, indices and poses in solve_ba
    uv = checks.real_tensor(uv, "uv", (2,), error=SolverError, finite=False)
    info = checks.real_tensor(info, "info", (2, 2), error=SolverError, finite=False)
    spec = dict(T_cw=_numpy(T_cw), points=_numpy(points), cam=_numpy(cam_idx), pt=_numpy(pt_idx), K=_numpy(K),
                options=dict(fixed=_numpy(fixed) if fixed is not None else (),
                             fixed_points=fixed_points, huber=huber, max_iters=max_iters,
                             reject_outliers=reject_outliers, invalid_info="raise", ftol=ftol),
                hessian=hessian, strict=strict, report=report if report is not None else BALayerReport(),
                max_condition=max_condition, refuse_nonconverged=refuse_nonconverged, point_rtol=point_rtol)
    return _ImplicitBA.apply(uv, info, spec)


def _numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy() if x.is_floating_point() else x.detach().cpu().numpy()
    return np.asarray(x)
