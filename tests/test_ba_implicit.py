"""Implicit differentiation of the BA (`ba_layer`): against central finite differences of the full
solve and against autograd through unrolled Gauss-Newton; failure modes are reported, never NaN."""
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.ba_problems import make_problem, project  # noqa: E402
from momentba_plugin.ba import BAGradientWarning, BALayerReport, ba_layer, solve_ba  # noqa: E402
from momentba_plugin.ba.lm import _State  # noqa: E402
from momentba_plugin.ba.problem import build_problem  # noqa: E402
from momentba_plugin.ba.schur import ReducedSystem  # noqa: E402
from momentba_plugin.errors import SolverError  # noqa: E402
from momentba_plugin.geometry import lie_torch  # noqa: E402


def _problem(noise_scale=0.5, seed=3, n_points=40):
    return make_problem(4, n_points, seed=seed, rot_noise=0.01, trans_noise=0.02, point_noise=0.05, noise_scale=noise_scale)


def _weights(pb, seed=1):
    rng = np.random.default_rng(seed)
    return rng.normal(size=pb.T_init.shape), rng.normal(size=pb.points_init.shape)


def _loss_of_solution(pb, uv, info, wT, wP, huber=5.991):
    r = solve_ba(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, uv, info, pb.K, fixed=(0, 1), huber=huber,
                 max_iters=200, ftol=1e-16, xtol=1e-16)
    return float((wT * r.T_cw).sum() + (wP * r.points).sum())


def _implicit_grads(pb, wT, wP, huber=5.991, **kw):
    uv = torch.tensor(pb.uv, requires_grad=True)
    info = torch.tensor(pb.info, requires_grad=True)
    report = BALayerReport()
    T, P = ba_layer(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, uv, info, pb.K, fixed=(0, 1), huber=huber,
                    report=report, **kw)
    loss = (torch.tensor(wT) * T).sum() + (torch.tensor(wP) * P).sum()
    g_uv, g_info = torch.autograd.grad(loss, (uv, info))
    return g_uv.numpy(), g_info.numpy(), report


def _directional_fd(pb, wT, wP, d_uv, d_info, h, huber=5.991):
    plus = _loss_of_solution(pb, pb.uv + h * d_uv, pb.info + h * d_info, wT, wP, huber)
    minus = _loss_of_solution(pb, pb.uv - h * d_uv, pb.info - h * d_info, wT, wP, huber)
    return (plus - minus) / (2 * h)


def _directions(pb, seed=2):
    rng = np.random.default_rng(seed)
    d_uv = rng.normal(size=pb.uv.shape)
    A = rng.normal(size=pb.info.shape)
    d_info = 0.5 * (A + A.transpose(0, 2, 1)) * np.abs(pb.info).max(axis=(1, 2))[:, None, None]
    return d_uv, d_info


@pytest.mark.parametrize("huber", [5.991, None])
def test_exact_implicit_gradient_matches_finite_differences(huber):
    pb = _problem()
    wT, wP = _weights(pb)
    g_uv, g_info, report = _implicit_grads(pb, wT, wP, huber=huber, hessian="exact")
    assert report.backward_ok and np.isfinite(report.condition)
    d_uv, d_info = _directions(pb)
    fd_uv = _directional_fd(pb, wT, wP, d_uv, 0 * d_info, 1e-3, huber)
    fd_info = _directional_fd(pb, wT, wP, 0 * d_uv, d_info, 1e-4, huber)
    assert np.sum(g_uv * d_uv) == pytest.approx(fd_uv, rel=1e-4)
    assert np.sum(g_info * d_info) == pytest.approx(fd_info, rel=1e-4)


def test_gauss_newton_implicit_gradient_at_small_residuals():
    """The Gauss-Newton Hessian drops the residual curvature: its error grows with the residuals
    (measured on this problem: 1.4e-4 at 1e-3x the nominal pixel noise, 1.2e-2 at 0.1x, 3.8e-2 at
    0.5x), so it meets the 1e-4 bound only at near-zero residuals; `hessian="exact"` is the default."""
    pb = _problem(noise_scale=1e-4)
    wT, wP = _weights(pb)
    g_uv, _, report = _implicit_grads(pb, wT, wP, hessian="gauss_newton")
    d_uv, _ = _directions(pb)
    fd_uv = _directional_fd(pb, wT, wP, d_uv, 0 * pb.info, 1e-3)
    assert np.sum(g_uv * d_uv) == pytest.approx(fd_uv, rel=1e-4)


def _unrolled_gauss_newton_loss(pb, uv, info, wT, wP, T_star, X_star, steps=7):
    """Gauss-Newton on a dense torch graph from the (detached) solution, differentiated by autograd."""
    free = torch.tensor([2, 3])
    T0 = torch.tensor(T_star)
    X0 = torch.tensor(X_star)
    cam, pt = torch.tensor(pb.cam_idx), torch.tensor(pb.pt_idx)
    fx, fy, cx, cy = pb.K
    L = torch.linalg.cholesky(0.5 * (info + info.transpose(1, 2)))

    def outputs(x):
        T = T0.clone()
        T[free] = lie_torch.se3_exp(x[:12].reshape(2, 6)) @ T0[free]
        return T, X0 + x[12:].reshape(-1, 3)

    def residuals(x):
        T, X = outputs(x)
        Xc = (T[cam, :3, :3] @ X[pt][:, :, None])[:, :, 0] + T[cam, :3, 3]
        r = uv - torch.stack([fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy], 1)
        return (L.transpose(1, 2) @ r[:, :, None]).reshape(-1)

    x = torch.zeros(12 + X0.numel(), dtype=torch.float64)
    for _ in range(steps):
        J = torch.autograd.functional.jacobian(residuals, x, create_graph=True, vectorize=True)
        e = residuals(x)
        x = x - torch.linalg.solve(J.T @ J, J.T @ e)
    T, X = outputs(x)
    return (torch.tensor(wT) * T).sum() + (torch.tensor(wP) * X).sum()


def test_exact_implicit_gradient_matches_unrolled_gauss_newton():
    pb = _problem(n_points=16)
    wT, wP = _weights(pb)
    g_uv, g_info, _ = _implicit_grads(pb, wT, wP, huber=None, hessian="exact")
    r = solve_ba(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, fixed=(0, 1), huber=None,
                 max_iters=200, ftol=1e-16)
    uv = torch.tensor(pb.uv, requires_grad=True)
    info = torch.tensor(pb.info, requires_grad=True)
    loss = _unrolled_gauss_newton_loss(pb, uv, info, wT, wP, r.T_cw, r.points)
    u_uv, u_info = torch.autograd.grad(loss, (uv, info))
    u_info = 0.5 * (u_info + u_info.transpose(1, 2))        # the layer sees only sym(W)
    g_info = 0.5 * (g_info + g_info.transpose(0, 2, 1))
    assert np.linalg.norm(g_uv - u_uv.numpy()) <= 1e-4 * np.linalg.norm(u_uv.numpy())
    assert np.linalg.norm(g_info - u_info.numpy()) <= 1e-4 * np.linalg.norm(u_info.numpy())


def test_gradient_flows_to_pose_loss_only_through_free_poses():
    pb = _problem()
    uv = torch.tensor(pb.uv, requires_grad=True)
    info = torch.tensor(pb.info, requires_grad=True)
    T, P = ba_layer(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, uv, info, pb.K)
    (T[0] ** 2).sum().backward()                      # a fixed pose: no dependence on the observations
    assert torch.all(uv.grad == 0) and torch.all(info.grad == 0)


def test_missing_gauge_is_reported_not_nan():
    pb = _problem()
    uv = torch.tensor(pb.uv, requires_grad=True)
    info = torch.tensor(pb.info, requires_grad=True)
    report = BALayerReport()
    T, P = ba_layer(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, uv, info, pb.K, fixed=(0,), report=report)
    with pytest.warns(BAGradientWarning, match="ill-conditioned|singular"):
        (T ** 2).sum().backward()
    assert report.backward_ok is False and torch.isfinite(uv.grad).all() and torch.all(uv.grad == 0)
    T, P = ba_layer(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, uv, info, pb.K, fixed=(), strict=True)
    with pytest.raises(SolverError, match="gauge"):
        (T ** 2).sum().backward()


def test_non_converged_forward_is_reported():
    pb = _problem()
    uv = torch.tensor(pb.uv, requires_grad=True)
    info = torch.tensor(pb.info, requires_grad=True)
    report = BALayerReport()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        T, P = ba_layer(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, uv, info, pb.K, max_iters=1, report=report)
        (T ** 2).sum().backward()
    assert any(issubclass(w.category, BAGradientWarning) for w in caught)
    assert report.forward.converged is False and report.backward_ok is False
    assert torch.all(uv.grad == 0)
    with pytest.raises(SolverError, match="converge"):
        ba_layer(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, uv, info, pb.K, max_iters=1, strict=True)


# ------------------------------------------------------------------ weak points (seen once, no parallax)
def _window_with_weak_points(seed, one_view=True, far=True):
    """A 4-camera window (cameras 0, 1 fixed) with 30 ordinary points, plus optionally a point seen by
    camera 2 only, 6 m in front of it, and a point 1e8 m away (~3e-7 deg parallax) seen by cameras 1, 2
    and 3 at its exact projections. Returns (problem dict, indices of the weak points)."""
    pb = make_problem(4, 30, seed=seed, rot_noise=0.01, trans_noise=0.02, point_noise=0.05, noise_scale=0.5)
    rng = np.random.default_rng(seed + 100)
    T = pb.T_true
    centres = -np.einsum("mji,mj->mi", T[:, :3, :3], T[:, :3, 3])
    pts, inits, cams, weak = [], [], [], []
    if one_view:
        X = centres[2] + T[2, :3, :3].T @ np.array([0.3, -0.2, 6.0])
        pts.append(X), inits.append(X + rng.normal(scale=0.05, size=3)), cams.append([2])
    if far:
        X = centres[1] + T[1, :3, :3].T @ (np.array([0.1, 0.05, 1.0]) * 1e8)
        pts.append(X), inits.append(X * 1.01), cams.append([1, 2, 3])
    n = len(pb.points_true)
    cam, pt = [pb.cam_idx], [pb.pt_idx]
    for j, c in enumerate(cams):
        cam.append(np.array(c)), pt.append(np.full(len(c), n + j))
        weak.append(n + j)
    cam, pt = np.concatenate(cam), np.concatenate(pt)
    points = np.vstack([pb.points_true] + [p[None] for p in pts])
    m = len(cam) - len(pb.cam_idx)
    uv_new = project(T, points, cam[-m:], pt[-m:], pb.K)[0] if m else np.zeros((0, 2))
    if one_view:                                    # the one-view point's pixel is noisy; the far point's exact
        uv_new[0] += rng.normal(scale=0.5, size=2)
    cov = np.concatenate([pb.cov, np.repeat(np.diag([0.5, 0.3])[None], m, 0)])
    w = dict(T0=pb.T_init, P0=np.vstack([pb.points_init] + [p[None] for p in inits]), cam=cam, pt=pt,
             uv=np.concatenate([pb.uv, uv_new]), info=np.linalg.inv(cov), K=pb.K)
    return w, weak


def _solve_window(w, uv, info, polish=5):
    """(T_cw, points) of the full solve (float64), then `polish` Newton steps on the gradient (LM
    accepts a step only when the cost drops, which stops it at about sqrt(eps) from the optimum;
    the steps here need no cost decrease, so the optimum is reached to rounding)."""
    r = solve_ba(w["T0"], w["P0"], w["cam"], w["pt"], uv, info, w["K"], fixed=(0, 1), max_iters=500,
                 ftol=1e-16, xtol=1e-16, gtol=0.0)
    prob = build_problem(r.T_cw, r.points, w["cam"], w["pt"], uv, info, w["K"], fixed=(0, 1))
    state = _State(prob, ~r.rejected)
    T, X = r.T_cw, r.points
    for _ in range(polish):
        ne = state.linearize(T, X, "exact")
        dc, dp = ReducedSystem(ne, 1e-12).solve(-ne.gc, -ne.gp)   # a tiny damping keeps weak points finite
        T, X = state.apply(T, X, dc, dp)
    return T, X


def _weak_window_check(seed, target, one_view=True, far=True):
    """(report, implicit directional derivatives (uv, info), central differences (uv, info), the
    gradient norm on the ordinary observations) of a loss on the free poses and/or the ordinary points."""
    w, weak = _window_with_weak_points(seed, one_view, far)
    rng = np.random.default_rng(seed)
    wT = rng.normal(size=w["T0"].shape) * (target in ("poses", "both"))
    wT[:2] = 0.0
    wP = rng.normal(size=w["P0"].shape) * (target in ("points", "both"))
    wP[weak] = 0.0
    uv = torch.tensor(w["uv"], requires_grad=True)
    info = torch.tensor(w["info"], requires_grad=True)
    report = BALayerReport()
    T, P = ba_layer(w["T0"], w["P0"], w["cam"], w["pt"], uv, info, w["K"], fixed=(0, 1), report=report, strict=True)
    g_uv, g_info = (g.numpy() for g in torch.autograd.grad((torch.tensor(wT) * T).sum() + (torch.tensor(wP) * P).sum(),
                                                             (uv, info)))
    d_uv = rng.normal(size=w["uv"].shape)
    L = np.linalg.cholesky(w["info"])
    A = rng.normal(size=w["info"].shape)
    d_info = L @ (A + A.transpose(0, 2, 1)) @ L.transpose(0, 2, 1)      # relative: W + h d_info stays SPD

    def loss(s_uv, s_info):
        T_cw, points = _solve_window(w, w["uv"] + s_uv * d_uv, w["info"] + s_info * d_info)
        return float((wT * T_cw).sum() + (wP * points).sum())

    h_uv, h_info = 1e-3, 3e-4
    fd_uv = (loss(h_uv, 0) - loss(-h_uv, 0)) / (2 * h_uv)
    fd_info = (loss(0, h_info) - loss(0, -h_info)) / (2 * h_info)
    ordinary = ~np.isin(w["pt"], weak)
    return (report, weak, (np.sum(g_uv * d_uv), np.sum(g_info * d_info)), (fd_uv, fd_info),
            np.linalg.norm(g_uv[ordinary]))


#: largest relative difference implicit vs central differences measured over seeds 0-7 and the six
#: windows of `test_weak_points_are_held_and_the_rest_is_exact`: 8.4e-6 (uv), 2.8e-6 (info)
WEAK_FD_RTOL = 1e-4


@pytest.mark.parametrize("seed", [0, 5])
@pytest.mark.parametrize("one_view, far", [(True, False), (False, True), (True, True)])
@pytest.mark.parametrize("target", ["poses", "points"])
def test_weak_points_are_held_and_the_rest_is_exact(seed, one_view, far, target):
    """A point seen by one camera and a point at ~3e-7 deg parallax are listed in the report, and the
    gradient of the free poses / the other points is nonzero and equals central differences of the
    full solve."""
    report, weak, ours, fd, g_norm = _weak_window_check(seed, target, one_view, far)
    assert report.backward_ok and list(report.weak_points) == weak
    reasons = iter(report.weak_reasons)
    if one_view:
        assert next(reasons) == "seen by one camera"
    if far:
        assert next(reasons).startswith("parallax") and "over 3 cameras" in report.weak_reasons[-1]
    assert np.all(report.weak_eig_ratio <= 1e-10)
    assert g_norm > 1e-3                              # the ordinary observations get a real gradient
    assert ours[0] == pytest.approx(fd[0], rel=WEAK_FD_RTOL)
    assert ours[1] == pytest.approx(fd[1], rel=WEAK_FD_RTOL)


def test_ordinary_windows_report_no_weak_points():
    pb = _problem()
    wT, wP = _weights(pb)
    _, _, report = _implicit_grads(pb, wT, wP)
    assert report.backward_ok and report.weak_points.size == 0 and report.weak_reasons == []
