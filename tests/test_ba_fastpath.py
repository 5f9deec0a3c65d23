"""The compiled BA core (ba/_fastba.c via ba/fastba.py) against the numpy code it stands in for.

Each case computes the same quantities twice, with MOMENTBA_NO_FASTPATH=1 (the numpy reference) and
without it (the kernel). Only the order of the sums differs, so the tolerances are relative to the
largest entry of each array (measured over 6 seeds x the 4 cases x both Huber modes: at most 8.3e-16
for the normal equations, 5.6e-15 for the reduced camera matrix S; the LM's solutions of the 113
local BAs of a 120-frame TartanAir ncc run differ by at most 3.3e-11 in the poses, with the same
iterations and inliers).
"""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.ba_problems import make_problem  # noqa: E402
from momentba_plugin import native  # noqa: E402
from momentba_plugin.ba import fastba, solve_ba, solve_pose  # noqa: E402
from momentba_plugin.ba.lm import _State  # noqa: E402
from momentba_plugin.ba.problem import build_problem  # noqa: E402
from momentba_plugin.ba.schur import ReducedSystem, truncated_point_factors  # noqa: E402
from momentba_plugin.errors import SolverError  # noqa: E402

pytestmark = pytest.mark.skipif(fastba._library() is None, reason="compiled BA core not built (pip install -e .)")

RTOL = 1e-12  # relative to the largest entry of each array: 180x the largest measured (S)


@pytest.fixture
def both(monkeypatch):
    """run(f) -> (f() on the numpy path, f() in the compiled core)."""

    def run(f):
        monkeypatch.setenv(native.ENV_DISABLE, "1")
        assert not fastba.available()
        ref = f()
        monkeypatch.delenv(native.ENV_DISABLE)
        assert fastba.available()
        return ref, f()

    return run


def _close(got, want, rtol=RTOL):
    got, want = np.asarray(got, float), np.asarray(want, float)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=rtol * max(np.abs(want).max(initial=0.0), 1e-300))


def _problem(seed=0, duplicates=False, fixed_points=None, huber=5.991):
    """A local-BA-like problem with outliers at the perturbed start; ``duplicates``: 40 observations
    repeated with other pixels (a camera that sees one point twice)."""
    pb = make_problem(6, 120, seed=seed, outlier_fraction=0.15)
    cam, pt, uv, info = pb.cam_idx, pb.pt_idx, pb.uv, pb.info
    if duplicates:
        rows = np.random.default_rng(seed).choice(len(cam), 40, replace=False)
        cam, pt = np.r_[cam, cam[rows]], np.r_[pt, pt[rows]]
        uv, info = np.r_[uv, uv[rows] + 0.7], np.r_[info, info[rows]]
    prob = build_problem(pb.T_init, pb.points_init, cam, pt, uv, info, pb.K, fixed=(0, 1), fixed_points=fixed_points,
                         huber=huber)
    return prob, _State(prob, prob.valid.copy())


CASES = [dict(), dict(duplicates=True), dict(fixed_points=np.arange(0, 120, 7)), dict(huber=None)]


@pytest.mark.parametrize("case", CASES, ids=["plain", "duplicates", "fixed_points", "no_huber"])
@pytest.mark.parametrize("mode", ["irls", "exact"])
def test_linearisation_matches_numpy(both, case, mode):
    prob, state = _problem(**case)
    assert case.get("huber", 1) is None or (state.squared_errors(prob.T_cw, prob.points)[0] > prob.huber_k ** 2).any()
    ref, fast = both(lambda: state.linearize(prob.T_cw, prob.points, mode))
    for name in ("Hcc", "gc", "Hpp", "gp", "Hcp"):
        _close(getattr(fast, name), getattr(ref, name))


@pytest.mark.parametrize("case", CASES[:3], ids=["plain", "duplicates", "fixed_points"])
def test_squared_errors_match_numpy(both, case):
    prob, state = _problem(**case)

    def errors():
        state._errors_at = None
        return state.squared_errors(prob.T_cw, prob.points)

    (s0, z0), (s1, z1) = both(errors)
    _close(s1, s0)
    np.testing.assert_array_equal(z1, z0)  # the same products and sums in the same order
    _, s2, z2 = fastba.linearize(state.observations, prob.T_cw, prob.points, prob.huber_k, True)
    np.testing.assert_array_equal(s2, s1)  # what the linearisation gives on the way is the same
    np.testing.assert_array_equal(z2, z1)


@pytest.mark.parametrize("lam", [0.0, 1e-3])
@pytest.mark.parametrize("case", CASES[:3], ids=["plain", "duplicates", "fixed_points"])
def test_reduced_system_and_its_solution_match_numpy(both, case, lam):
    prob, state = _problem(**case)
    ne = state.linearize(prob.T_cw, prob.points, "exact")
    rng = np.random.default_rng(7)
    rc, rp = rng.standard_normal(ne.gc.shape), rng.standard_normal(ne.gp.shape)

    def reduce_and_solve():
        system = ReducedSystem(ne, lam)
        return system.S, system.Linv, system.singular_points, system.solve(rc, rp), system.camera_covariances()

    ref, fast = both(reduce_and_solve)
    for got, want in zip(fast[:2], ref[:2]):
        _close(got, want)
    np.testing.assert_array_equal(fast[2], ref[2])
    for got, want in zip(fast[3], ref[3]):
        _close(got, want, 1e-9)  # a solve: the rounding differences times the condition of S
    _close(fast[4], ref[4], 1e-9)


def test_reduction_with_given_point_factors_matches_numpy(both):
    """The implicit layer's route: M^T M (eigen-truncated) in place of each Hpp^-1."""
    prob, state = _problem(seed=3)
    ne = state.linearize(prob.T_cw, prob.points, "exact")
    M, _, _ = truncated_point_factors(ne.Hpp, 1e-6)
    ref, fast = both(lambda: ReducedSystem(ne, 0.0, point_factors=M).S)
    _close(fast, ref)


def test_singular_point_blocks_are_flagged_alike(both):
    """A free point seen by one camera only: its 3x3 block is rank 2, held fixed on both paths."""
    pb = make_problem(6, 120, seed=4)
    q = pb.pt_idx[0]
    keep = (pb.pt_idx != q) | (np.arange(len(pb.pt_idx)) == np.flatnonzero(pb.pt_idx == q).max())
    assert pb.cam_idx[keep & (pb.pt_idx == q)] >= 2  # seen once, by a free camera
    prob = build_problem(pb.T_init, pb.points_init, pb.cam_idx[keep], pb.pt_idx[keep], pb.uv[keep], pb.info[keep],
                         pb.K, fixed=(0, 1))
    state = _State(prob, prob.valid.copy())
    ne = state.linearize(prob.T_cw, prob.points, "irls")
    ref, fast = both(lambda: (ReducedSystem(ne, 0.0).singular_points, ReducedSystem(ne, 0.0).Linv))
    np.testing.assert_array_equal(fast[0], ref[0])
    assert fast[0].any()
    assert not fast[1][fast[0]].any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_solve_ba_gives_the_numpy_solution(both, seed):
    pb = make_problem(8, 300, seed=seed, outlier_fraction=0.1)
    ref, fast = both(lambda: solve_ba(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K,
                                      fixed=pb.fixed, reject_outliers=True, compute_covariance=True))
    assert fast.iterations == ref.iterations
    np.testing.assert_array_equal(fast.inliers, ref.inliers)
    _close(fast.T_cw, ref.T_cw, 1e-9)
    _close(fast.points, ref.points, 1e-9)
    assert fast.cost_final == pytest.approx(ref.cost_final, rel=1e-9)
    _close(fast.pose_cov, ref.pose_cov, 1e-6)


def test_disabled_by_the_environment(monkeypatch):
    monkeypatch.setenv(native.ENV_DISABLE, "1")
    assert not fastba.available()
    monkeypatch.setenv(native.ENV_DISABLE, "0")
    assert fastba.available()


def test_an_inconsistent_structure_is_a_solver_error():
    prob, state = _problem()
    s = state.structure
    ne = state.linearize(prob.T_cw, prob.points, "irls")
    index = s.cross_index
    bad_pt = index._arrays[1].copy()
    bad_pt[3] = s.n_pt + 5
    with pytest.raises(SolverError, match="mba_reduce found an observation id out of range"):
        fastba.reduce(fastba.CrossIndex(index._arrays[0], bad_pt, *index._arrays[2:]), ne.Hcc, ne.Hpp, ne.Hcp)
    beyond = fastba.Observations(state.cam, state.pt + len(prob.points), s.fc, s.fp, s.n_cam, s.n_pt, s.cross.size,
                                 state.uv_t, state.U_t, prob.K)
    with pytest.raises(SolverError, match="mba_squared_errors"):
        fastba.squared_errors(beyond, prob.T_cw, prob.points)
    with pytest.raises(SolverError, match="mba_linearize"):
        fastba.linearize(beyond, prob.T_cw, prob.points, prob.huber_k, True)


@pytest.mark.parametrize("seed", [0, 1])
def test_solve_pose_gives_the_numpy_solution(both, seed):
    """Pose-only tracking (4 rounds, Huber then plain) with 15 % outliers: the same inliers and pose."""
    pb = make_problem(4, 400, seed=seed, outlier_fraction=0.15)
    sees = pb.cam_idx == 3
    ref, fast = both(lambda: solve_pose(pb.T_init[3], pb.points_true[pb.pt_idx[sees]], pb.uv[sees], pb.info[sees],
                                        pb.K, compute_covariance=True))
    assert fast.iterations == ref.iterations
    np.testing.assert_array_equal(fast.inliers, ref.inliers)
    assert 0 < fast.n_inliers < sees.sum()
    _close(fast.T_cw, ref.T_cw, 1e-9)
    _close(fast.cov, ref.cov, 1e-6)


@pytest.mark.parametrize("seed", [2, 3, 4])
@pytest.mark.parametrize("far", [0.0, 0.3])
@pytest.mark.parametrize("huber", [5.991, np.inf])
def test_the_compiled_pose_lm_follows_the_numpy_loop(both, seed, far, huber):
    """`fastba.pose_lm` (the whole LM loop in C) against pose_only's numpy loop: the same iterations
    and inliers, poses within 2e-8 (the largest difference over 40 seeds x these 4 cases was 1.1e-9).
    `far` starts 0.3 rad and 0.37 m off, so the first steps take se3_exp's closed-form branch."""
    from momentba_plugin.geometry.lie import se3_exp

    pb = make_problem(4, 400, seed=seed, outlier_fraction=0.15)
    sees = pb.cam_idx == 3
    T0 = se3_exp(np.array([0.2, -0.1, 0.3, far, -far, 0.5 * far]) * (far > 0)) @ pb.T_init[3]
    ref, fast = both(lambda: solve_pose(T0, pb.points_true[pb.pt_idx[sees]], pb.uv[sees], pb.info[sees], pb.K,
                                        huber=huber))
    assert fast.iterations == ref.iterations > 4
    np.testing.assert_array_equal(fast.inliers, ref.inliers)
    _close(fast.T_cw, ref.T_cw, 2e-8)
    _close(fast.cost, ref.cost, 1e-9)


def test_the_compiled_pose_lm_refuses_an_inconsistent_structure():
    pb = make_problem(2, 50, seed=0)
    n = 20
    obs = fastba.Observations(np.zeros(n), np.arange(n) + 5, np.zeros(n), np.full(n, -1), 1, 0, 0,
                              pb.uv[:n].T, np.tile([[1.0], [0.0], [1.0]], n), pb.K)
    with pytest.raises(SolverError, match="mba_pose_lm"):
        fastba.pose_lm(obs, pb.points_true[:n], pb.T_init[1], 5.991, 10, 1e-6)


@pytest.mark.numerics
def test_the_baseline_instance_gives_the_same_numbers(tmp_path, monkeypatch):
    """The reduction has an AVX2 instance beside the baseline x86-64 one (GCC target_clones, picked
    by the CPU). The kernel built without it (-DMB_NO_DISPATCH: what a CPU without AVX2 runs) must
    give bit-identical S, factors and G on the same inputs (no FMA, no reassociation)."""
    import ctypes
    import shutil
    import subprocess

    compiler = shutil.which("gcc")
    if compiler is None:
        pytest.skip("no gcc to build the baseline instance")
    source = Path(fastba.__file__).with_name("_fastba.c")
    lib_path = tmp_path / "fastba_baseline.so"
    subprocess.run([compiler, "-O3", "-std=c99", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared",
                    "-DMB_NO_DISPATCH", str(source), "-o", str(lib_path), "-lm"], check=True)
    baseline = ctypes.CDLL(str(lib_path))
    baseline.mba_reduce.argtypes = fastba._library().mba_reduce.argtypes
    baseline.mba_reduce.restype = ctypes.c_int
    checked = 0
    for seed in range(3):
        for case in CASES[:3]:
            prob, state = _problem(seed=seed, **case)
            s = state.structure
            ne = state.linearize(prob.T_cw, prob.points, "exact")
            args = (s.cross_index, ne.Hcc, ne.Hpp, ne.Hcp)
            default = fastba.reduce(*args)
            with monkeypatch.context() as m:
                m.setattr(fastba, "_library", lambda: baseline)
                base = fastba.reduce(*args)
            for a, b in zip(default, base):
                np.testing.assert_array_equal(a, b)
            checked += 1
    assert checked == 9
