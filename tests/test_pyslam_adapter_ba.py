"""adapters.pyslam.optimizer against pyslam's optimizer contract.

pyslam read at luigifreda/pyslam commit e7a0628acc71469a950096fa267d9bf76d22a04f
(pyslam/slam/optimizer_g2o.py: local_bundle_adjustment, pose_optimization). The map is built
from a synthetic scene with exact geometry: ground-truth poses and points, projections with
per-keypoint anisotropic Gaussian noise of known covariance, a few gross outliers; stand-ins in
`tests/pyslam_contract.py` carry it with pyslam's attributes. References: the ground truth, and
MomentBA's own `solve_ba` / `solve_pose` on the same arrays.
"""
import numpy as np
import pytest

from adapters.pyslam import optimizer
from momentba_plugin.ba import solve_ba, solve_pose
from momentba_plugin.errors import ConfigError
from momentba_plugin.geometry.lie import se3_exp

import pyslam_contract as pc

FX, FY, CX, CY, W, H = 400.0, 400.0, 320.0, 240.0, 640, 480


def look_at_poses(n, rng):
    """n T_cw looking at the origin region from a 1 m arc at z = -5 m."""
    T = np.zeros((n, 4, 4))
    for i in range(n):
        c = np.array([-0.5 + i / max(n - 1, 1), 0.05 * rng.standard_normal(), -5.0])
        z = -c / np.linalg.norm(c)
        x = np.cross([0, 1, 0], z)
        x /= np.linalg.norm(x)
        R_wc = np.stack([x, np.cross(z, x), z], axis=1)
        T[i, :3, :3] = R_wc.T
        T[i, :3, 3] = -R_wc.T @ c
        T[i, 3, 3] = 1
    return T


def project(T, X):
    Xc = X @ T[:3, :3].T + T[:3, 3]
    return np.stack([FX * Xc[:, 0] / Xc[:, 2] + CX, FY * Xc[:, 1] / Xc[:, 2] + CY], axis=1)


def random_covariances(n, rng, ratio=25.0, sigma_small=0.15):
    """(n, 2, 2) px^2: eigenvalues sigma_small^2 and ratio * sigma_small^2, random orientation."""
    a = rng.uniform(0, np.pi, n)
    R = np.stack([np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)], -1)
    lam = np.stack([np.full(n, sigma_small ** 2), np.full(n, ratio * sigma_small ** 2)], -1)
    return R @ (lam[:, :, None] * np.swapaxes(R, 1, 2))


def build_map(seed=0, n_kf=6, n_pts=120, n_out=6, with_info=True):
    """Stand-in keyframes/points; returns (keyframes, points, truth dict)."""
    rng = np.random.default_rng(seed)
    cam = pc.Camera(FX, FY, CX, CY, W, H)
    T_gt = look_at_poses(n_kf, rng)
    X_gt = rng.uniform([-1.5, -1.0, -1.0], [1.5, 1.0, 1.0], (n_pts, 3))
    kfs, obs_cov = [], []
    for k in range(n_kf):
        uv = project(T_gt[k], X_gt)
        cov = random_covariances(n_pts, rng)
        noise = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((n_pts, 2)))
        T0 = T_gt[k] if k in (0, n_kf - 1) else se3_exp(rng.normal(0, [0.03] * 3 + [0.01] * 3)) @ T_gt[k]
        f = pc.Frame.from_arrays(cam, uv + noise, T0)
        if with_info:
            f.kps_cov, f.kps_info = cov, np.linalg.inv(cov)
        kf = pc.KeyFrame(f, kid=k)
        kf.kps_cov, kf.kps_info = getattr(f, "kps_cov", None), getattr(f, "kps_info", None)
        kfs.append(kf)
        obs_cov.append(cov)
    points = [pc.MapPoint(X_gt[j] + rng.normal(0, 0.05, 3)) for j in range(n_pts)]
    for j, p in enumerate(points):
        for kf in kfs:
            p.add_observation(kf, j)
    # gross outliers: (keyframe, point) pairs whose keypoint is moved by 25-40 px
    out_k = rng.choice(np.arange(1, n_kf - 1), n_out)
    out_j = rng.choice(n_pts, n_out, replace=False)
    shift = rng.uniform(25, 40, n_out)[:, None] * np.array([[0.6, 0.8]])
    for k, j, s in zip(out_k, out_j, shift):
        kfs[k].kps[j] += s.astype(np.float32)
        kfs[k].kpsu[j] += s
    return kfs, points, dict(T=T_gt, X=X_gt, outliers={(int(k), int(j)) for k, j in zip(out_k, out_j)})


def pose_errors(T_est, T_gt):
    """Camera-centre distance (m) per pose."""
    c = lambda T: -np.swapaxes(T[:, :3, :3], 1, 2) @ T[:, :3, 3:4]
    return np.linalg.norm(c(T_est) - c(T_gt), axis=(1, 2))


def as_arrays(kfs, points):
    """The same problem for solve_ba: observations of every point in every keyframe."""
    rows = [(k, j) for j, p in enumerate(points) for kf, idx in p.observations() for k in [kfs.index(kf)]]
    cam = np.array([r[0] for r in rows])
    pt = np.array([r[1] for r in rows])
    uv = np.array([kfs[k].kpsu[j] for k, j in rows], dtype=np.float64)
    info = np.array([kfs[k].kps_info[j] for k, j in rows])
    T = np.array([kf.Tcw() for kf in kfs])
    X = np.array([p.pt() for p in points])
    return T, X, cam, pt, uv, info


@pytest.fixture(autouse=True)
def configured():
    pc.FeatureTrackerShared.feature_manager = pc.FeatureManager(num_levels=1)
    optimizer.configure(pc.FeatureTrackerShared, max_outliers_ratio=0.9)
    yield


def test_local_ba_matches_own_ba_and_ground_truth():
    kfs, points, gt = build_map(seed=1)
    T, X, cam, pt, uv, info = as_arrays(kfs, points)
    ours = solve_ba(T, X, cam, pt, uv, info, (FX, FY, CX, CY), fixed=(0, len(kfs) - 1), reject_outliers=True)
    ours_out = {(int(cam[o]), int(pt[o])) for o in np.flatnonzero(~ours.inliers)}
    err0 = pose_errors(T, gt["T"])

    mse, ratio = optimizer.local_bundle_adjustment(kfs[:-1], points, keyframes_ref=[kfs[-1]])

    T_ad = np.array([kf.Tcw() for kf in kfs])
    err_ad, err_own = pose_errors(T_ad, gt["T"]), pose_errors(ours.T_cw, gt["T"])
    assert err_ad[1:-1].max() < 0.3 * err0[1:-1].min()  # the BA recovers the free poses (to the noise)
    np.testing.assert_allclose(err_ad, err_own, atol=1e-3)  # like our own BA (metres)
    X_ad = np.array([p.pt() for p in points])
    assert np.median(np.linalg.norm(X_ad - gt["X"], axis=1)) < 0.2 * np.median(np.linalg.norm(X - gt["X"], axis=1))
    removed = {(kfs.index(kf), j) for j, p in enumerate(points) for kf in kfs
               if kf.get_point_match(j) is None}
    assert gt["outliers"] <= removed and gt["outliers"] <= ours_out  # every injected outlier goes
    # the rest are noise tails beyond chi2 5.991 (5% of a chi2(2)); the two schedules differ only in
    # the second stage (pyslam drops the Huber kernel there), so they may disagree on borderline ones
    assert len(removed ^ ours_out) <= 0.01 * len(cam)
    assert ratio == pytest.approx(len(removed) / len(cam))
    # mean chi^2 of the inliers with correctly modelled noise: 2 (2 dof) less what the fit absorbs,
    # 2 (1440 - 384) / 1440 = 1.47 for 720 edges and 384 unknowns, a little less after the tail cut
    assert 1.0 < mse < 1.8
    assert all(kf.lba_count == 1 for kf in kfs)
    assert all(p.normal_updates == [True] for p in points)  # update_normal_and_depth(force=True)


def test_anisotropic_information_beats_octave_weights():
    """Same map and noise; with kps_info the free poses end closer to the truth than with pyslam's
    inv_level_sigmas2[octave] * I fallback (the map carries no kps_info)."""
    wins = 0
    for seed in range(3):
        errs = []
        for with_info in (True, False):
            kfs, points, gt = build_map(seed=10 + seed, with_info=with_info, n_out=0)
            optimizer.local_bundle_adjustment(kfs[:-1], points, keyframes_ref=[kfs[-1]])
            errs.append(pose_errors(np.array([kf.Tcw() for kf in kfs]), gt["T"])[1:-1].mean())
        wins += errs[0] < errs[1]
    assert wins == 3


def test_fixed_points_and_kid0_fixed():
    kfs, points, gt = build_map(seed=2, n_out=0)
    X0 = np.array([p.pt() for p in points])
    T0 = kfs[0].Tcw()
    optimizer.local_bundle_adjustment(kfs[:-1], points, keyframes_ref=[kfs[-1]], fixed_points=True)
    np.testing.assert_array_equal(np.array([p.pt() for p in points]), X0)
    assert all(p.normal_updates == [] for p in points)
    np.testing.assert_allclose(kfs[0].Tcw(), T0, atol=1e-12)  # kid 0 is fixed (and rewritten as is)


class Flag:
    def __init__(self, value):
        self.value = value


def test_abort_before_start_changes_nothing():
    kfs, points, _ = build_map(seed=3, n_out=0)
    T0 = [kf.Tcw() for kf in kfs]
    assert optimizer.local_bundle_adjustment(kfs, points, abort_flag=Flag(True)) == (-1, 0)
    assert all(np.array_equal(kf.Tcw(), t) and kf.lba_count == 0 for kf, t in zip(kfs, T0))


def test_bad_keyframes_and_points_are_left_out():
    kfs, points, _ = build_map(seed=4, n_out=0)
    kfs[2]._is_bad = True
    points[0]._is_bad = True
    T_bad, X_bad = kfs[2].Tcw(), points[0].pt()
    optimizer.local_bundle_adjustment(kfs[:-1], points, keyframes_ref=[kfs[-1]])
    np.testing.assert_array_equal(kfs[2].Tcw(), T_bad)
    assert kfs[2].lba_count == 0
    np.testing.assert_array_equal(points[0].pt(), X_bad)


def test_stereo_observations_are_refused():
    kfs, points, _ = build_map(seed=5, n_out=0)
    kfs[1].kps_ur = np.full(len(kfs[1].kps), 12.0)
    with pytest.raises(ConfigError, match="sensor_type: mono"):
        optimizer.local_bundle_adjustment(kfs, points)


def test_unconfigured_optimizer_says_what_to_do(monkeypatch):
    monkeypatch.setattr(optimizer, "_context", None)
    kfs, points, _ = build_map(seed=6, n_out=0)
    kfs[1].kps_info = None
    with pytest.raises(ConfigError, match="install"):
        optimizer.local_bundle_adjustment(kfs, points)


def test_fallback_information_is_the_octave_sigma():
    pc.FeatureTrackerShared.feature_manager = pc.FeatureManager(num_levels=3, scale_factor=2.0)
    cam = pc.Camera(FX, FY, CX, CY, W, H)
    f = pc.Frame.from_arrays(cam, np.zeros((3, 2)), np.eye(4), octaves=[0, 1, 2])
    info = optimizer.observation_information(f, [0, 1, 2])
    np.testing.assert_allclose(info, np.array([1.0, 0.25, 1 / 16])[:, None, None] * np.eye(2))
    f.kps_info = np.full((3, 2, 2), np.nan)
    f.kps_info[1] = [[4.0, 1.0], [1.0, 2.0]]
    info = optimizer.observation_information(f, [0, 1, 2])
    np.testing.assert_allclose(info[1], [[4.0, 1.0], [1.0, 2.0]])
    np.testing.assert_allclose(info[2], np.eye(2) / 16)


def frame_with_points(seed=0, n=80, n_out=8):
    rng = np.random.default_rng(seed)
    cam = pc.Camera(FX, FY, CX, CY, W, H)
    T_gt = look_at_poses(3, rng)[1]
    X = rng.uniform([-1.5, -1.0, -1.0], [1.5, 1.0, 1.0], (n, 3))
    cov = random_covariances(n, rng)
    uv = project(T_gt, X) + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((n, 2)))
    out = rng.choice(n, n_out, replace=False)
    uv[out] += rng.uniform(25, 40, (n_out, 1)) * np.array([[0.8, -0.6]])
    T0 = se3_exp(np.array([0.05, -0.03, 0.04, 0.01, -0.01, 0.02])) @ T_gt
    f = pc.Frame.from_arrays(cam, uv, T0)
    f.kps_cov, f.kps_info = cov, np.linalg.inv(cov)
    f.points[:] = [pc.MapPoint(x) for x in X]
    return f, T_gt, X, out


def test_pose_optimization_recovers_pose_and_flags_outliers():
    f, T_gt, X, out = frame_with_points()
    T0 = f.Tcw()
    mse, ok, n_valid = optimizer.pose_optimization(f)
    flagged = set(np.flatnonzero(f.outliers))
    assert ok and n_valid == len(X) - len(flagged)
    assert set(out) <= flagged and len(flagged) <= len(out) + 0.1 * len(X)  # plus chi2(2) noise tails
    e0, e1 = pose_errors(T0[None], T_gt[None])[0], pose_errors(f.Tcw()[None], T_gt[None])[0]
    assert e1 < 0.15 * e0  # to the noise level (mm at 5 m)
    ref = solve_pose(T0, X, f.kpsu.astype(np.float64), f.kps_info, (FX, FY, CX, CY))
    assert pose_errors(f.Tcw()[None], ref.T_cw[None])[0] < 2e-3  # like our own pose solver (metres)
    assert len(set(np.flatnonzero(~ref.inliers)) ^ flagged) <= 1
    assert 0 < mse < 4.0


def test_pose_optimization_with_too_few_points():
    f, _, _, _ = frame_with_points(n=10, n_out=0)
    f.points[2:] = None
    T0 = f.Tcw()
    assert optimizer.pose_optimization(f) == (0, False, 0)
    np.testing.assert_array_equal(f.Tcw(), T0)


def test_pose_optimization_not_ok_keeps_pose():
    f, _, _, _ = frame_with_points(n=12, n_out=6)  # 6 inliers < 10
    T0 = f.Tcw()
    _, ok, n_valid = optimizer.pose_optimization(f)
    assert not ok and n_valid < 10
    np.testing.assert_array_equal(f.Tcw(), T0)
