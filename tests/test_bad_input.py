"""Bad input to the public API (`SimilarityTracker.track`, `moment_covariance`, `solve_ba`,
`solve_pose`, `ba_layer`): every case is a `MomentBAError` subclass naming the argument and the
problem, or a documented per-element flag -- never a silent NaN or a numpy/torch traceback.
The shared checks live in `momentba_plugin/checks.py`."""
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.ba_problems import make_problem  # noqa: E402
from momentba_plugin import moment_covariance  # noqa: E402
from momentba_plugin.ba import BALayerReport, ba_layer, solve_ba, solve_pose  # noqa: E402
from momentba_plugin.covariance import CovFlag  # noqa: E402
from momentba_plugin.errors import ConfigError, SolverError  # noqa: E402
from momentba_plugin.frontend import SimilarityTracker  # noqa: E402

PB = make_problem(3, 20, seed=9)


def _ba_args(**change):
    a = dict(T_cw=PB.T_init.copy(), points=PB.points_init.copy(), cam_idx=PB.cam_idx.copy(), pt_idx=PB.pt_idx.copy(),
             uv=PB.uv.copy(), info=PB.info.copy(), K=PB.K, fixed=PB.fixed)
    for key, value in change.items():
        a[key] = value(a[key]) if callable(value) else value
    return a


def _set(index, value):
    """A change that copies the array and sets one element (or slice)."""
    def change(a):
        a = np.array(a, dtype=np.result_type(a, np.asarray(value)))
        a[index] = value
        return a
    return change


BA_CASES = [
    ("nan pose", dict(T_cw=_set((1, 0, 3), np.nan)), r"T_cw: 1 of 3 poses are not finite .*poses \[1\]"),
    ("rotation not orthonormal", dict(T_cw=_set((2, 0, 0), 1.5)), r"T_cw: rotation block not orthonormal .*poses \[2\]"),
    ("last row", dict(T_cw=_set((1, 3, 0), 0.1)), r"T_cw: last row must be \(0, 0, 0, 1\) at poses \[1\]"),
    ("pose shape", dict(T_cw=lambda T: T[:, :3]), r"T_cw: expected shape \(N, 4, 4\)"),
    ("no camera", dict(T_cw=np.zeros((0, 4, 4)), cam_idx=[], pt_idx=[], uv=np.zeros((0, 2)), info=np.zeros((0, 2, 2))),
     "T_cw: expected at least one camera"),
    ("inf point", dict(points=_set((4, 2), np.inf)), r"points: 1 of 20 points are not finite .*points \[4\]"),
    ("nan pixel", dict(uv=_set((7, 0), np.nan)), r"uv: 1 of \d+ observations are not finite .*observations \[7\]"),
    ("complex pixels", dict(uv=lambda uv: uv.astype(complex)), "uv: expected real numbers .*complex128"),
    ("string pixels", dict(uv="12, 13"), "uv: expected real numbers"),
    ("pixel shape", dict(uv=lambda uv: np.c_[uv, uv[:, :1]]), r"uv: expected shape \(N, 2\)"),
    ("nan information", dict(info=_set((3, 1, 1), np.nan)), r"info: 1 of \d+ .*NaN or inf at observations \[3\]"),
    ("non-symmetric information", dict(info=_set((5, 0, 1), 0.7)), r"info: .*not symmetric at observations \[5\]"),
    ("non-positive information", dict(info=_set(6, np.diag([1.0, -1.0]))), r"info: .*not positive definite at observations \[6\]"),
    ("information length", dict(info=lambda W: W[:-1]), r"info: expected shape \(\d+, 2, 2\)"),
    ("camera index length", dict(cam_idx=lambda c: c[:-2]), r"cam_idx: expected shape \(\d+,\)"),
    ("camera index out of range", dict(cam_idx=_set(0, 3)), r"cam_idx: indices must lie in \[0, 3\).*entries \[0\]"),
    ("negative point index", dict(pt_idx=_set(2, -1)), r"pt_idx: indices must lie in \[0, 20\).*entries \[2\]"),
    ("fractional index", dict(cam_idx=lambda c: c + 0.5), "cam_idx: expected integer indices, .*non-integral"),
    ("string index", dict(pt_idx=lambda p: p.astype(str)), "pt_idx: expected integer indices"),
    ("fixed out of range", dict(fixed=(0, 7)), r"fixed: indices must lie in \[0, 3\)"),
    ("intrinsics", dict(K=(0.0, 500.0, 320.0, 240.0)), "K: expected"),
    ("intrinsics string", dict(K="fx"), "K: expected real numbers"),
    ("huber nan", dict(huber=np.nan), "huber.*finite"),
    ("huber negative", dict(huber=-1.0), "huber.*> 0"),
    ("max_iters", dict(max_iters=-1), "max_iters: expected an integer >= 0"),
]


@pytest.mark.parametrize("name, change, match", BA_CASES, ids=[c[0] for c in BA_CASES])
def test_solve_ba_bad_input(name, change, match):
    with pytest.raises(SolverError, match=match):
        solve_ba(**_ba_args(**change))


def test_solve_ba_empty_observations_are_a_valid_problem():
    r = solve_ba(**_ba_args(cam_idx=[], pt_idx=[], uv=[], info=np.zeros((0, 2, 2))))
    assert r.converged and r.cost_final == 0.0 and np.array_equal(r.T_cw, PB.T_init)


def test_solve_ba_rejects_bad_information_per_observation_on_request():
    info = PB.info.copy()
    info[[3, 5]] = np.nan
    r = solve_ba(**_ba_args(info=info), invalid_info="reject")
    assert r.rejected[[3, 5]].all() and np.isfinite(r.T_cw).all() and np.isfinite(r.points).all()


# ----------------------------------------------------------------------------- solve_pose
_M = PB.cam_idx == 2
POSE = dict(T_cw=PB.T_true[2], points_w=PB.points_true[PB.pt_idx[_M]], uv=PB.uv[_M], info=PB.info[_M], K=PB.K)
POSE_CASES = [
    ("nan pose", dict(T_cw=_set((0, 3), np.nan)), "T_cw: 1 of 1 poses are not finite"),
    ("pose shape", dict(T_cw=np.eye(3)), r"T_cw: expected one 4x4 pose"),
    ("pose string", dict(T_cw="identity"), "T_cw: expected real numbers"),
    ("point count", dict(points_w=lambda X: X[:-1]), r"points_w: expected one point per observation \(\d+ rows, as uv\)"),
    ("nan point", dict(points_w=_set((1, 0), np.nan)), r"points_w: 1 of \d+ points are not finite"),
    ("inf pixel", dict(uv=_set((2, 1), np.inf)), r"uv: 1 of \d+ observations are not finite .*\[2\]"),
    ("nan information", dict(info=_set(0, np.nan)), r"info: .*NaN or inf at observations \[0\]"),
    ("non-symmetric information", dict(info=_set((1, 1, 0), 5.0)), r"info: .*not symmetric at observations \[1\]"),
    ("information length", dict(info=lambda W: W[:3]), r"info: expected shape"),
    ("empty", dict(points_w=np.zeros((0, 3)), uv=np.zeros((0, 2)), info=np.zeros((0, 2, 2))), "at least 3"),
    ("rounds", dict(rounds=0), "rounds: expected an integer >= 1"),
]


@pytest.mark.parametrize("name, change, match", POSE_CASES, ids=[c[0] for c in POSE_CASES])
def test_solve_pose_bad_input(name, change, match):
    a = dict(POSE)
    for key, value in change.items():
        a[key] = value(a[key]) if callable(value) else value
    with pytest.raises(SolverError, match=match):
        solve_pose(**a)


# ----------------------------------------------------------------------------- ba_layer
LAYER_CASES = [
    ("string pixels", dict(uv="uv"), "uv: expected real numbers"),
    ("bool pixels", dict(uv=lambda uv: uv > 0), "uv: expected real numbers, got a torch.bool tensor"),
    ("complex information", dict(info=lambda W: W.to(torch.complex128)), "info: expected real numbers"),
    ("information shape", dict(info=lambda W: W[:, 0]), r"info: expected shape \(N, 2, 2\)"),
    ("nan pixel", dict(uv=lambda uv: torch.where(torch.arange(len(uv))[:, None] == 4, np.nan, uv)),
     r"uv: 1 of \d+ observations are not finite .*\[4\]"),
    ("non-positive information", dict(info=lambda W: W * torch.tensor([1.0, -1.0]).diag()),
     "info: .*not positive definite"),
    ("index out of range", dict(pt_idx=lambda p: p + 1), r"pt_idx: indices must lie in \[0, 20\)"),
    ("fixed string", dict(fixed="first"), "fixed: expected integer indices"),
    ("point_rtol", dict(point_rtol=2.0), "point_rtol: expected a number < 1"),
    ("report", dict(report={}), "report: expected a BALayerReport"),
]


@pytest.mark.parametrize("name, change, match", LAYER_CASES, ids=[c[0] for c in LAYER_CASES])
def test_ba_layer_bad_input(name, change, match):
    a = dict(T_cw=PB.T_init, points=PB.points_init, cam_idx=PB.cam_idx, pt_idx=PB.pt_idx, uv=torch.tensor(PB.uv),
             info=torch.tensor(PB.info), K=PB.K)
    for key, value in change.items():
        a[key] = value(a[key]) if callable(value) else value
    with pytest.raises(SolverError, match=match):
        ba_layer(**a)


def test_ba_layer_without_observations_has_zero_gradients():
    uv = torch.zeros((0, 2), dtype=torch.float64, requires_grad=True)
    info = torch.zeros((0, 2, 2), dtype=torch.float64, requires_grad=True)
    report = BALayerReport()
    T, P = ba_layer(PB.T_init, PB.points_init, [], [], uv, info, PB.K, report=report)
    (T.sum() + P.sum()).backward()
    assert report.backward_ok and uv.grad.shape == (0, 2) and torch.equal(T, torch.tensor(PB.T_init))


def test_ba_layer_integer_pixels_become_float64():
    T, P = ba_layer(PB.T_init, PB.points_init, PB.cam_idx, PB.pt_idx, torch.tensor(np.rint(PB.uv)).long(),
                    torch.tensor(PB.info), PB.K)
    assert T.dtype == torch.float64 and torch.isfinite(T).all() and torch.isfinite(P).all()


# ----------------------------------------------------------------------------- moment_covariance
R = torch.randn(4, 9, 9, generator=torch.Generator().manual_seed(0))
MU = torch.full((4, 2), 4.0)
COV = dict(response=R, mu=MU, tau=0.1, eig_min=0.1, eig_max=10.0)
COV_CASES = [
    ("nan mu", dict(mu=MU.clone().index_fill_(0, torch.tensor([2]), np.nan)), r"mu: 1 of 4 rows are not finite .*\[2\]"),
    ("mu shape", dict(mu=MU[:3]), r"mu: expected shape \(4, 2\)"),
    ("mu string", dict(mu="centre"), "mu: expected real numbers"),
    ("complex mu", dict(mu=MU.to(torch.complex64)), "mu: expected real numbers"),
    ("numpy response", dict(response=R.numpy()), "response: expected a floating torch tensor"),
    ("integer response", dict(response=R.long()), "response: expected a floating torch tensor"),
    ("response shape", dict(response=R[0]), "response: expected a floating torch tensor"),
    ("empty maps", dict(response=torch.zeros(4, 0, 9)), "response: expected maps of at least 1 x 1 cells"),
    ("float mask", dict(valid=torch.ones(4, 9, 9)), "valid: expected a bool tensor"),
    ("mask shape", dict(valid=torch.ones(4, 9, 8, dtype=torch.bool)), "valid: expected a bool tensor"),
    ("tau zero", dict(tau=0.0), "tau: expected a number > 0"),
    ("tau nan", dict(tau=float("nan")), "tau: expected a finite number"),
    ("tau string", dict(tau="0.1"), "tau: expected a number"),
    ("eig bounds", dict(eig_min=20.0), "eig_min: expected eig_min <= eig_max"),
    ("sigma_w", dict(sigma_w=-1.0), "sigma_w: expected a number > 0"),
]


@pytest.mark.parametrize("name, change, match", COV_CASES, ids=[c[0] for c in COV_CASES])
def test_moment_covariance_bad_input(name, change, match):
    with pytest.raises(ConfigError, match=match):
        moment_covariance(**{**COV, **change})


def test_moment_covariance_flags_a_nan_map_and_handles_no_maps():
    C = R.clone()
    C[1, 3, 3] = np.nan
    res = moment_covariance(C, MU, tau=0.1, eig_min=0.1, eig_max=10.0, return_details=True)
    assert res.flags[1] & int(CovFlag.NAN) and torch.equal(res.Sigma[1], 10.0 * torch.eye(2))
    assert torch.isfinite(res.Sigma).all()
    assert moment_covariance(torch.zeros(0, 9, 9), torch.zeros(0, 2), tau=0.1, eig_min=0.1, eig_max=10.0).shape == (0, 2, 2)


# ----------------------------------------------------------------------------- SimilarityTracker.track
def _pair():
    rng = np.random.default_rng(3)
    big = cv2.GaussianBlur(rng.random((200, 260)).astype(np.float32), (0, 0), 1.5)
    a, b = big[20:140, 20:180], big[20:140, 18:178]                  # b(x + 2) = a(x)
    return (a * 255 / big.max()).astype(np.uint8), (b * 255 / big.max()).astype(np.uint8)


KPS = np.array([[40.0, 50.0], [80.0, 60.0], [100.0, 30.0], [60.0, 80.0]])


@pytest.fixture(scope="module")
def tracker():
    return SimilarityTracker("ncc")


@pytest.mark.parametrize("where, value", [("ref_kps", np.nan), ("ref_kps", np.inf), ("ref_kps", 1e300),
                                          ("predicted", -np.inf), ("predicted", 1e7)])
def test_track_flags_a_bad_row_and_tracks_the_rest(tracker, where, value):
    a, b = _pair()
    clean = tracker.track(a, b, KPS)
    kps, pred = KPS.copy(), KPS.copy()
    (kps if where == "ref_kps" else pred)[1, 0] = value
    res = tracker.track(a, b, kps, predicted=pred)
    assert not res.valid[1] and np.isnan(res.kps[1]).all() and res.flags[1] == int(CovFlag.INPUT)
    assert np.array_equal(res.cov[1], tracker.options.eig_max * np.eye(2)) and res.fb_error[1] == np.inf
    others = [0, 2, 3]
    assert clean.valid[others].all() and np.array_equal(res.valid[others], clean.valid[others])
    np.testing.assert_allclose(res.kps[others], clean.kps[others], atol=1e-9)
    np.testing.assert_allclose(res.kps[others], KPS[others] + [2.0, 0.0], atol=0.2)


TRACK_CASES = [
    ("string keypoints", dict(ref_kps=np.array([["1", "2"]])), "ref_kps: expected real numbers"),
    ("complex keypoints", dict(ref_kps=KPS.astype(complex)), "ref_kps: expected real numbers"),
    ("keypoint shape", dict(ref_kps=KPS[:, None]), r"ref_kps: expected shape \(N, 2\)"),
    ("no keypoints", dict(ref_kps=None), "ref_kps: expected an array"),
    ("prediction length", dict(predicted=KPS[:3]), r"predicted: expected shape \(4, 2\)"),
    ("nan image", dict(cur_image=np.full((120, 160), np.nan, np.float32)), "cur_image: image contains NaN"),
    ("complex image", dict(ref_image=np.zeros((120, 160), complex)), "ref_image: unsupported dtype complex128"),
    ("no image", dict(ref_image=None), "ref_image: expected a numpy array"),
    ("tiny image", dict(cur_image=np.zeros((4, 160), np.uint8)), "cur_image: image of shape"),
]


@pytest.mark.parametrize("name, change, match", TRACK_CASES, ids=[c[0] for c in TRACK_CASES])
def test_track_bad_input(tracker, name, change, match):
    a, b = _pair()
    args = {**dict(ref_image=a, cur_image=b, ref_kps=KPS, predicted=None), **change}
    with pytest.raises(ConfigError, match=match):
        tracker.track(**args)


def test_track_empty_keypoints(tracker):
    a, b = _pair()
    res = tracker.track(a, b, [])
    assert len(res) == 0 and res.kps.shape == (0, 2)
