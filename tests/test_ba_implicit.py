"""Implicit differentiation of the BA (`ba_layer`): against central finite differences of the full
solve and against autograd through unrolled Gauss-Newton; failure modes are reported, never NaN."""
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.ba_problems import make_problem  # noqa: E402
from momentba_plugin.ba import BAGradientWarning, BALayerReport, ba_layer, solve_ba  # noqa: E402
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
