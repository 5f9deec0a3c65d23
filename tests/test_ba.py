"""Tests of the LM + Schur bundle adjustment, the pose-only solver and their bad-input handling.

Ground truth comes from synthetic problems (benchmarks/ba_problems.py) with known poses, points and
pixel covariances; the cost is checked against an independent evaluation of the formula.
"""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.ba_problems import constant_info, isotropic_info, make_problem, pose_errors  # noqa: E402
from momentba_plugin.ba import ba_cost, solve_ba, solve_pose  # noqa: E402
from momentba_plugin.ba import jacobians as jac  # noqa: E402
from momentba_plugin.errors import SolverError  # noqa: E402
from momentba_plugin.geometry.lie import se3_exp, se3_inverse, se3_log  # noqa: E402


def _solve(pb, info=None, **kw):
    return solve_ba(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info if info is None else info,
                    pb.K, fixed=pb.fixed, **kw)


def _reference_cost(T, X, pb, huber=5.991):
    """sum rho(e), e^2 = r^T Sigma^-1 r, computed by a different route (solve with Sigma)."""
    Xc = (T[pb.cam_idx, :3, :3] @ X[pb.pt_idx][:, :, None])[:, :, 0] + T[pb.cam_idx, :3, 3]
    fx, fy, cx, cy = pb.K
    r = pb.uv - np.column_stack([fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy])
    e2 = np.einsum("oi,oi->o", r, np.linalg.solve(pb.cov, r[:, :, None])[:, :, 0])
    k = np.sqrt(huber)
    e = np.sqrt(e2)
    return np.sum(np.where(e <= k, 0.5 * e2, k * e - 0.5 * huber))


def test_cost_matches_independent_formula():
    pb = make_problem(5, 100, seed=1, outlier_fraction=0.1)
    for T, X in ((pb.T_init, pb.points_init), (pb.T_true, pb.points_true)):
        c = ba_cost(T, X, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K)
        assert c == pytest.approx(_reference_cost(T, X, pb), rel=1e-10)
    # huber=None: plain half sum of squares
    c = ba_cost(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, huber=None)
    assert c == pytest.approx(_reference_cost(pb.T_init, pb.points_init, pb, huber=1e300), rel=1e-10)


def test_whitened_jacobians_match_finite_differences():
    pb = make_problem(3, 20, seed=2)
    T, X = pb.T_init, pb.points_init
    U = np.linalg.cholesky(pb.info).transpose(0, 2, 1)
    Ut, uvt = jac.whitening_rows(U), pb.uv.T

    def e_of(T_, X_):
        return jac.whitened_residuals(jac.camera_points(T_, X_, pb.cam_idx, pb.pt_idx), uvt, Ut, np.array(pb.K))

    Xc = jac.camera_points(T, X, pb.cam_idx, pb.pt_idx)
    Jc, Jp = jac.whitened_jacobians(Xc, T[pb.cam_idx, :3, :3].transpose(1, 2, 0), Ut, np.array(pb.K))
    h = 1e-6
    for d in range(6):
        xi = np.zeros(6)
        xi[d] = h
        Tp = se3_exp(xi)[None] @ T
        Tm = se3_exp(-xi)[None] @ T
        np.testing.assert_allclose((e_of(Tp, X) - e_of(Tm, X)) / (2 * h), Jc[:, d], rtol=1e-5, atol=1e-5)
    for d in range(3):
        dX = np.zeros(3)
        dX[d] = h
        np.testing.assert_allclose((e_of(T, X + dX) - e_of(T, X - dX)) / (2 * h), Jp[:, d], rtol=1e-5, atol=1e-5)


def test_noise_free_problem_recovers_ground_truth():
    pb = make_problem(8, 300, seed=3, noise_scale=0.0, rot_noise=0.02, trans_noise=0.1, point_noise=0.2)
    r = _solve(pb)
    assert r.converged and r.cost_final < 1e-12 * r.cost_initial
    rot, trans = pose_errors(r.T_cw, pb.T_true)
    assert rot.max() < 1e-7 and trans.max() < 1e-7
    assert np.abs(r.points - pb.points_true).max() < 1e-6
    assert np.array_equal(r.T_cw[:2], pb.T_init[:2])          # fixed poses untouched


def test_anisotropic_weighting_beats_isotropic_and_constant():
    errors = {"anisotropic": [], "isotropic": [], "constant": []}
    for seed in range(6):
        pb = make_problem(8, 250, seed=100 + seed)
        infos = {"anisotropic": pb.info, "isotropic": isotropic_info(pb.cov), "constant": constant_info(len(pb.uv))}
        for name, W in infos.items():
            r = _solve(pb, W, huber=None)
            rot, trans = pose_errors(r.T_cw[2:], pb.T_true[2:])
            errors[name].append(trans.mean())
    mean = {k: float(np.mean(v)) for k, v in errors.items()}
    # clear margins, and the per-seed ordering holds in most seeds
    assert mean["anisotropic"] < 0.8 * mean["isotropic"], mean
    assert mean["anisotropic"] < 0.8 * mean["constant"], mean
    wins = np.mean(np.array(errors["anisotropic"]) < np.array(errors["isotropic"]))
    assert wins >= 5 / 6, errors


def test_outliers_are_rejected_and_poses_recovered():
    pb = make_problem(8, 300, seed=4, outlier_fraction=0.1)
    r = _solve(pb, reject_outliers=True)
    planted = pb.outlier
    assert r.rejected[planted].mean() > 0.93     # a few land near their point's other views
    assert r.rejected[~planted].mean() < 0.12      # chi2 95% test flags ~5%, plus neighbours of outliers
    assert r.inliers[planted].mean() < 0.07
    rot, trans = pose_errors(r.T_cw[2:], pb.T_true[2:])
    m = ~planted                                             # oracle: the same problem without the outliers
    r0 = solve_ba(pb.T_init, pb.points_init, pb.cam_idx[m], pb.pt_idx[m], pb.uv[m], pb.info[m], pb.K, fixed=pb.fixed)
    _, trans0 = pose_errors(r0.T_cw[2:], pb.T_true[2:])
    assert trans.mean() < 1.5 * trans0.mean()
    plain = _solve(pb, huber=None)
    _, trans_ls = pose_errors(plain.T_cw[2:], pb.T_true[2:])
    assert trans.mean() < 0.5 * trans_ls.mean()


def test_pose_nees_is_about_six():
    nees = []
    for seed in range(60):
        pb = make_problem(6, 150, seed=200 + seed)
        r = _solve(pb, huber=None, compute_covariance=True)
        assert r.pose_cov is not None, r.message
        free = np.arange(2, 6)
        err = se3_log(pb.T_true[free] @ se3_inverse(r.T_cw[free]))      # T_true = exp(err) T_est
        nees += [float(e @ np.linalg.solve(C, e)) for e, C in zip(err, r.pose_cov[free])]
        assert np.all(r.pose_cov[:2] == 0)
    # 60 seeds x 4 poses (correlated within a seed): the mean's standard error is about 0.4
    assert 5.0 < np.mean(nees) < 7.5, np.mean(nees)


def test_reject_mode_reports_iterations_and_costs():
    pb = make_problem(5, 100, seed=5)
    r = _solve(pb, max_iters=3)
    assert r.iterations <= 3 and r.cost_final < r.cost_initial and len(r.cost_history) >= 2
    assert r.time_s > 0 and r.inliers.shape == (len(pb.uv),)


# ---------------------------------------------------------------- bad input

def test_invalid_information_raises_or_is_rejected():
    pb = make_problem(4, 50, seed=6)
    bad = pb.info.copy()
    bad[3] = np.nan
    bad[7] = [[1.0, 0.0], [0.0, -1.0]]          # not SPD
    bad[9] = [[1.0, 0.5], [0.0, 1.0]]           # not symmetric
    with pytest.raises(SolverError, match="info"):
        _solve(pb, bad)
    r = _solve(pb, bad, invalid_info="reject")
    assert r.rejected[[3, 7, 9]].all() and not r.inliers[[3, 7, 9]].any()
    assert np.isfinite(r.T_cw).all() and np.isfinite(r.points).all() and np.isfinite(r.cost_final)


def test_observations_behind_camera_are_rejected():
    pb = make_problem(4, 50, seed=7)
    X = pb.points_init.copy()
    j = pb.pt_idx[0]
    X[j] = pb.T_init[0, :3, :3].T @ (np.array([0.0, 0.0, -5.0]) - pb.T_init[0, :3, 3])   # behind camera 0
    r = solve_ba(pb.T_init, X, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, fixed=pb.fixed)
    assert r.rejected[pb.pt_idx == j].any() and "behind" in r.message
    assert np.isfinite(r.T_cw).all() and np.isfinite(r.points).all()


def test_degenerate_problems_do_not_crash():
    pb = make_problem(4, 50, seed=8)
    # empty
    r = solve_ba(pb.T_init, pb.points_init, [], [], np.zeros((0, 2)), np.zeros((0, 2, 2)), pb.K)
    assert r.cost_final == 0.0 and np.array_equal(r.T_cw, pb.T_init) and r.converged
    # single camera, fixed: points along their rays only, finite output
    m = pb.cam_idx == 0
    r = solve_ba(pb.T_init[:1], pb.points_init, pb.cam_idx[m], pb.pt_idx[m], pb.uv[m], pb.info[m], pb.K, fixed=(0,))
    assert np.isfinite(r.points).all() and r.cost_final <= r.cost_initial
    # everything fixed
    r = solve_ba(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, fixed=range(4),
        fixed_points=range(len(pb.points_init)))
    assert "nothing to optimise" in r.status and r.cost_final == r.cost_initial
    # a point very far away (at "infinity" numerically)
    X = pb.points_init.copy()
    X[0] = X[0] * 1e9
    r = solve_ba(pb.T_init, X, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, fixed=pb.fixed)
    assert np.isfinite(r.T_cw).all() and np.isfinite(r.points).all()
    # no gauge: still finite (damping), covariance refused with a message
    r = solve_ba(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, fixed=(), compute_covariance=True)
    assert np.isfinite(r.T_cw).all() and (r.pose_cov is None or np.isfinite(r.pose_cov).all())


@pytest.mark.parametrize("change, match", [
    (lambda a: a.update(points=np.full((3, 3), np.inf)), "points"),
    (lambda a: a.update(uv=np.zeros((2, 2))), "cam_idx|uv|info"),
    (lambda a: a.update(cam_idx=a["cam_idx"] + 100), "cam_idx"),
    (lambda a: a.update(K=(0.0, 1.0, 0.0, 0.0)), "K"),
    (lambda a: a.update(T_cw=np.zeros((2, 4, 4))), "T_cw"),
    (lambda a: a.update(fixed=(99,)), "fixed"),
])
def test_malformed_input_raises_solver_error(change, match):
    pb = make_problem(3, 20, seed=9)
    a = dict(T_cw=pb.T_init, points=pb.points_init, cam_idx=pb.cam_idx, pt_idx=pb.pt_idx, uv=pb.uv, info=pb.info,
             K=pb.K, fixed=pb.fixed)
    change(a)
    with pytest.raises(SolverError, match=match):
        solve_ba(**a)


# ---------------------------------------------------------------- pose only

def test_pose_only_recovers_pose_and_flags_outliers():
    pb = make_problem(3, 300, seed=10, outlier_fraction=0.15)
    m = pb.cam_idx == 2
    T0 = se3_exp(np.array([0.05, -0.03, 0.04, 0.02, -0.01, 0.015])) @ pb.T_true[2]
    r = solve_pose(T0, pb.points_true[pb.pt_idx[m]], pb.uv[m], pb.info[m], pb.K, compute_covariance=True)
    rot, trans = pose_errors(r.T_cw[None], pb.T_true[2][None])
    assert rot[0] < 2e-3 and trans[0] < 1e-2
    planted = pb.outlier[m]
    assert (~r.inliers[planted]).mean() > 0.95 and r.inliers[~planted].mean() > 0.9
    assert r.cov is not None and np.all(np.linalg.eigvalsh(r.cov) > 0)


def test_pose_only_bad_input():
    pb = make_problem(3, 30, seed=11)
    m = pb.cam_idx == 2
    with pytest.raises(SolverError, match="T_cw"):
        solve_pose(np.eye(3), pb.points_true[pb.pt_idx[m]], pb.uv[m], pb.info[m], pb.K)
    with pytest.raises(SolverError, match="at least 3"):
        solve_pose(pb.T_true[2], pb.points_true[pb.pt_idx[m]][:2], pb.uv[m][:2], pb.info[m][:2], pb.K)


def test_cost_matches_gtsam_graph_error():
    gtsam = pytest.importorskip("gtsam")
    pb = make_problem(4, 60, seed=12, outlier_fraction=0.1)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    Kc = gtsam.Cal3_S2(pb.K[0], pb.K[1], 0.0, pb.K[2], pb.K[3])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(np.sqrt(5.991))
    for c, T in enumerate(pb.T_init):
        values.insert(gtsam.symbol("x", c), gtsam.Pose3(np.linalg.inv(T)))
    for j, P in enumerate(pb.points_init):
        values.insert(gtsam.symbol("l", j), gtsam.Point3(*P))
    for i in range(len(pb.uv)):
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Gaussian.Information(pb.info[i]))
        graph.add(gtsam.GenericProjectionFactorCal3_S2(pb.uv[i], noise, gtsam.symbol("x", int(pb.cam_idx[i])),
                                                        gtsam.symbol("l", int(pb.pt_idx[i])), Kc))
    ours = ba_cost(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K)
    assert ours == pytest.approx(graph.error(values), rel=1e-8)


def _per_observation_normal_equations(state, T, X, exact: bool):
    """Reference normal equations by a loop over observations: J_i (2 x 9) from the single-observation
    Jacobians, Huber IRLS weight, and (exact mode, outside the Huber region) the projection
    (I - n n^T) on the Hessian rows; summed per free camera / free point."""
    p = state.prob
    k = p.huber_k
    F, P = state.free_cams.size, state.free_pts.size
    cid = {c: i for i, c in enumerate(state.free_cams)}
    pid = {q: i for i, q in enumerate(state.free_pts)}
    Hcc, gc, Hpp, gp = np.zeros((F, 6, 6)), np.zeros((F, 6)), np.zeros((P, 3, 3)), np.zeros((P, 3))
    Hcp = []
    for o in range(state.cam.size):
        c, q = state.cam[o], state.pt[o]
        Xc = (T[c, :3, :3] @ X[q] + T[c, :3, 3])[:, None]
        U = state.U_t[:, o:o + 1]
        e = jac.whitened_residuals(Xc, state.uv_t[:, o:o + 1], U, p.K)[:, 0]
        Jc, Jp = jac.whitened_jacobians(Xc, T[c, :3, :3][:, :, None], U, p.K)
        J = np.concatenate([Jc[:, :, 0], Jp[:, :, 0]], axis=1)
        norm = np.linalg.norm(e)
        w = 1.0 if norm <= k else k / norm
        J, e = np.sqrt(w) * J, np.sqrt(w) * e
        Jh = J - np.outer(e, e) @ J / (e @ e) if (exact and norm > k) else J
        H, g = Jh.T @ Jh, J.T @ e
        if c in cid:
            Hcc[cid[c]] += H[:6, :6]
            gc[cid[c]] += g[:6]
        if q in pid:
            Hpp[pid[q]] += H[6:, 6:]
            gp[pid[q]] += g[6:]
        if c in cid and q in pid:
            Hcp.append(H[:6, 6:])
    return Hcc, gc, Hpp, gp, np.stack(Hcp, axis=-1)


@pytest.mark.parametrize("mode", ["irls", "exact"])
def test_vectorised_normal_equations_equal_the_per_observation_sums(mode):
    from momentba_plugin.ba.lm import _State
    from momentba_plugin.ba.problem import build_problem

    pb = make_problem(4, 30, seed=5, outlier_fraction=0.2)  # at the truth the outliers lie beyond Huber's k
    prob = build_problem(pb.T_true, pb.points_true, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, fixed=(0, 1))
    state = _State(prob, prob.valid.copy())
    T, X = prob.T_cw, prob.points
    _, s, _ = state.evaluate(T, X)
    assert (s > prob.huber_k ** 2).sum() >= 5 and (s <= prob.huber_k ** 2).sum() >= 5
    ne = state.linearize(T, X, mode)
    Hcc, gc, Hpp, gp, Hcp = _per_observation_normal_equations(state, T, X, exact=mode == "exact")
    for got, want in ((ne.Hcc, Hcc), (ne.gc, gc), (ne.Hpp, Hpp), (ne.gp, gp), (ne.Hcp, Hcp)):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_lm_state_recomputes_residuals_at_a_new_estimate():
    """The state keeps the last evaluated estimate's residuals; a different (T, X) is evaluated anew."""
    from momentba_plugin.ba.lm import _State
    from momentba_plugin.ba.problem import build_problem

    pb = make_problem(3, 20, seed=3)
    prob = build_problem(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, fixed=(0, 1))
    state = _State(prob, prob.valid.copy())
    for T, X in ((pb.T_init, pb.points_init), (pb.T_true, pb.points_true), (pb.T_init, pb.points_true)):
        cost, _, _ = state.evaluate(T, X)
        assert cost == pytest.approx(_reference_cost(T, X, pb), rel=1e-10)
