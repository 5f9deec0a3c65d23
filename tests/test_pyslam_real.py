"""The adapters inside the real pyslam (commit 8a7b88b, built by ``make test-pyslam`` from
../shared/pyslam): install() on pyslam's own modules, a real Frame / KeyFrame carrying the
covariances, and pyslam's main_vo.py path (VisualOdometryEducational) driven by our ``track``.

Skipped where pyslam is not importable (``make test`` in the project's venv); ``make
test-pyslam`` sets MOMENTBA_REQUIRE_PYSLAM=1, which turns that skip into a failure. The reference
for the VO test is KITTI's ground truth (the shared clip).
"""
import importlib.util
import os

import cv2
import numpy as np
import pytest

from conftest import data_path

if importlib.util.find_spec("pyslam") is None:
    if os.environ.get("MOMENTBA_REQUIRE_PYSLAM") == "1":
        raise RuntimeError("MOMENTBA_REQUIRE_PYSLAM=1 but pyslam is not importable: source $PYSLAM_HOME/env.sh")
    pytest.skip("pyslam is not importable here (make test-pyslam builds it and runs these)", allow_module_level=True)

import adapters.pyslam as adapter  # noqa: E402
from adapters.pyslam import optimizer  # noqa: E402
from adapters.pyslam.tracker import MomentBAFeatureTracker  # noqa: E402

KITTI = "kitti_odometry"


@pytest.fixture
def installed(monkeypatch):
    monkeypatch.setenv("PYSLAM_USE_CPP", "false")
    adapter.install()
    yield
    adapter.uninstall()


@pytest.fixture(scope="module")
def kitti():
    from momentba_plugin.io import load_sequence

    return load_sequence(data_path(KITTI))


def pyslam_camera(seq, tmp_path):
    """pyslam's PinholeCamera from the launcher's config files for this sequence."""
    import argparse

    from adapters.pyslam.run import write_pyslam_config
    from pyslam.config import Config
    from pyslam.slam import PinholeCamera

    args = argparse.Namespace(dataset=seq.root, num_features=500)
    path = write_pyslam_config(seq, args, tmp_path, len(seq), {})
    root = os.path.dirname(os.path.dirname(importlib.util.find_spec("pyslam").origin))
    return PinholeCamera(Config(str(path), root_folder=root))


def test_install_patches_the_real_modules_and_uninstall_restores(monkeypatch):
    monkeypatch.setenv("PYSLAM_USE_CPP", "false")
    import pyslam.config  # noqa: F401  (first, as install() does)
    import pyslam.slam.optimizer_g2o as opt
    import pyslam.slam.relocalizer as relocalizer
    from pyslam.local_features import feature_tracker
    from pyslam.local_features.feature_tracker_configs import FeatureTrackerConfigs

    originals = opt.local_bundle_adjustment, opt.pose_optimization, relocalizer.pose_optimization
    adapter.install()
    try:
        assert opt.local_bundle_adjustment is optimizer.local_bundle_adjustment
        assert opt.local_bundle_adjustment_parallel is optimizer.local_bundle_adjustment_parallel
        assert opt.pose_optimization is optimizer.pose_optimization
        assert relocalizer.pose_optimization is optimizer.pose_optimization  # bound at import there
        config = FeatureTrackerConfigs.get_config_from_name("MOMENTBA_NCC")
        tracker = feature_tracker.feature_tracker_factory(**dict(config, num_features=50))
        assert isinstance(tracker, MomentBAFeatureTracker)
        orb = feature_tracker.feature_tracker_factory(**FeatureTrackerConfigs.ORB2)  # other configs: pyslam's
        assert not isinstance(orb, MomentBAFeatureTracker)
    finally:
        adapter.uninstall()
    assert (opt.local_bundle_adjustment, opt.pose_optimization, relocalizer.pose_optimization) == originals
    assert not hasattr(FeatureTrackerConfigs, "MOMENTBA_NCC")


def test_real_frame_and_keyframe_carry_covariances(installed, kitti, tmp_path):
    from pyslam.local_features.feature_tracker import feature_tracker_factory
    from pyslam.local_features.feature_tracker_configs import FeatureTrackerConfigs
    from pyslam.slam import Frame, KeyFrame
    from pyslam.slam.feature_tracker_shared import FeatureTrackerShared

    camera = pyslam_camera(kitti, tmp_path)
    tracker = feature_tracker_factory(**dict(FeatureTrackerConfigs.MOMENTBA_NCC, num_features=300))
    FeatureTrackerShared.set_feature_tracker(tracker, force=True)
    # what tracking.py prints before matching (crashed on a plain string before)
    assert FeatureTrackerShared.feature_matcher.matcher_type.name == "MOMENTBA"
    img = cv2.imread(kitti.image_paths[0])  # pyslam's reader: BGR colour
    frame = Frame(camera, img, img_id=0)
    n = len(frame.kps)
    assert 200 < n <= 300 and frame.kps_cov.shape == frame.kps_info.shape == (n, 2, 2)
    assert np.isfinite(frame.kps_info).all()
    np.testing.assert_allclose(frame.kps_info @ frame.kps_cov, np.broadcast_to(np.eye(2), (n, 2, 2)), atol=1e-8)
    kf = KeyFrame(frame, img)
    assert kf.kps_cov is frame.kps_cov and kf.kps_info is frame.kps_info
    info = optimizer.observation_information(kf, np.arange(n))
    np.testing.assert_array_equal(info, frame.kps_info)


class KittiScale:
    """The part of pyslam's GroundTruth that VisualOdometryEducational reads (type, and the pose and
    absolute scale of a frame), from the sequence's T_wc."""

    type = "kitti"

    def __init__(self, T_wc):
        self.T_wc = T_wc

    def getTimestampPoseAndAbsoluteScale(self, i):
        from scipy.spatial.transform import Rotation

        t = self.T_wc[i, :3, 3]
        qx, qy, qz, qw = Rotation.from_matrix(self.T_wc[i, :3, :3]).as_quat()
        scale = np.linalg.norm(t - self.T_wc[i - 1, :3, 3]) if i > 0 else 1.0
        return 0.1 * i, t[0], t[1], t[2], qx, qy, qz, qw, scale


def test_main_vo_path_keeps_its_points_and_follows_the_car(installed, kitti, tmp_path):
    """pyslam's VisualOdometryEducational tracks the kps_cur it is given back and re-detects only
    for LK: our track() keeps num_features points, and with ground-truth scale the estimated camera
    centre after 10 frames is within 10% of the distance driven (KITTI ground truth)."""
    from pyslam.local_features.feature_tracker import feature_tracker_factory
    from pyslam.local_features.feature_tracker_configs import FeatureTrackerConfigs
    from pyslam.slam.visual_odometry import VisualOdometryEducational

    camera = pyslam_camera(kitti, tmp_path)
    n_features, frames = 300, 10
    tracker = feature_tracker_factory(**dict(FeatureTrackerConfigs.MOMENTBA_NCC, num_features=n_features))
    vo = VisualOdometryEducational(camera, KittiScale(kitti.groundtruth), tracker)
    counts = []
    for i in range(frames):
        img = cv2.imread(kitti.image_paths[i], cv2.IMREAD_GRAYSCALE)
        vo.track(img, None, None, i, 0.1 * i)
        counts.append(len(vo.kps_ref))
    assert min(counts[1:]) >= 0.9 * n_features  # the points do not run out (592 -> 11 before)
    driven = kitti.groundtruth[frames - 1, :3, 3] - kitti.groundtruth[0, :3, 3]
    estimated = np.asarray(vo.cur_t).ravel()
    assert np.linalg.norm(estimated - driven) < 0.1 * np.linalg.norm(driven)


# --- local BA on pyslam's own KeyFrame / MapPoint / Map, against pyslam's own g2o local BA ------------
def real_map(camera, seed, with_info, n_kf=6, n_pts=120, n_out=6):
    """The synthetic map of test_pyslam_adapter_ba (ground-truth poses and points, per-keypoint
    anisotropic noise of known covariance, gross outliers) built from pyslam's classes."""
    from pyslam.slam import Frame, KeyFrame, Map, MapPoint
    from test_pyslam_adapter_ba import look_at_poses, random_covariances
    from adapters.pyslam.attach import set_covariances
    from momentba_plugin.geometry.lie import se3_exp

    rng = np.random.default_rng(seed)
    T_gt = look_at_poses(n_kf, rng)
    X_gt = rng.uniform([-1.5, -1.0, -1.0], [1.5, 1.0, 1.0], (n_pts, 3))
    K = camera.K
    world_map, kfs = Map(), []
    for k in range(n_kf):
        Xc = X_gt @ T_gt[k, :3, :3].T + T_gt[k, :3, 3]
        uv = (Xc[:, :2] / Xc[:, 2:]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        cov = random_covariances(n_pts, rng)
        uv = uv + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((n_pts, 2)))
        T0 = T_gt[k] if k in (0, n_kf - 1) else se3_exp(rng.normal(0, [0.03] * 3 + [0.01] * 3)) @ T_gt[k]
        f = Frame(camera, None, pose=T0)
        f.kps = f.kpsu = uv.astype(np.float32)
        f.kpsn = camera.unproject_points(f.kpsu)
        f.octaves = np.zeros(n_pts, np.uint8)
        f.sizes, f.angles = np.full(n_pts, 9.0, np.float32), np.full(n_pts, -1.0, np.float32)
        f.des = np.zeros((n_pts, 81), np.float32)
        f.points = np.full(n_pts, None, dtype=object)
        f.outliers = np.zeros(n_pts, bool)
        kf = KeyFrame(f)
        world_map.add_keyframe(kf)
        if with_info:
            set_covariances(kf, cov)
        kfs.append(kf)
    points = []
    for j in range(n_pts):
        p = MapPoint(X_gt[j] + rng.normal(0, 0.05, 3), np.zeros(3), kfs[0], j)  # kf_ref: its first keyframe
        world_map.add_point(p)
        for kf in kfs:
            p.add_observation(kf, j)
        points.append(p)
    out_k = rng.choice(np.arange(1, n_kf - 1), n_out)
    out_j = rng.choice(n_pts, n_out, replace=False)
    for k, j, s in zip(out_k, out_j, rng.uniform(25, 40, n_out)):
        kfs[k].kpsu[j] += np.float32(s) * np.array([0.6, 0.8], np.float32)
    return kfs, points, T_gt


def free_centre_errors(kfs, T_gt):
    """Mean camera-centre error (m) of the keyframes the local BA may move (1 .. n-2)."""
    from test_pyslam_adapter_ba import pose_errors

    return float(pose_errors(np.array([kf.Tcw() for kf in kfs]), T_gt)[1:-1].mean())


def run_lba(fn, camera, seed, with_info):
    import g2o

    kfs, points, T_gt = real_map(camera, seed, with_info)
    fn(kfs, points, [kfs[-1]], False, False, 10, abort_flag=g2o.Flag(), map_lock=None)
    assert all(kf.lba_count == 1 for kf in kfs)
    return free_centre_errors(kfs, T_gt)


def lba_errors(dataset_root, work) -> dict:
    """Mean free-keyframe centre error (m) per seed: initial, pyslam's g2o LBA (octave weights), ours with
    the octave weights, ours with each keypoint's information. Run under ``python -O`` (as pyslam
    runs): pyslam's MapPoint.remove_observation asserts that a point both is and is not in the keyframe."""
    import pathlib

    import pyslam.config  # noqa: F401  (first: puts pyslam's native modules on sys.path)
    import pyslam.slam.optimizer_g2o as opt
    from momentba_plugin.io import load_sequence

    g2o_lba = opt.local_bundle_adjustment
    adapter.install()
    from pyslam.local_features.feature_tracker import feature_tracker_factory  # the patched one
    from pyslam.local_features.feature_tracker_configs import FeatureTrackerConfigs
    from pyslam.slam.feature_tracker_shared import FeatureTrackerShared
    camera = pyslam_camera(load_sequence(dataset_root), pathlib.Path(work))
    tracker = feature_tracker_factory(**dict(FeatureTrackerConfigs.MOMENTBA_NCC, num_features=50))
    FeatureTrackerShared.set_feature_tracker(tracker, force=True)
    errors = {"g2o": [], "ours_octave": [], "ours_info": [], "initial": []}
    for seed in range(1, 4):
        errors["g2o"].append(run_lba(g2o_lba, camera, seed, False))
        errors["ours_octave"].append(run_lba(optimizer.local_bundle_adjustment, camera, seed, False))
        errors["ours_info"].append(run_lba(optimizer.local_bundle_adjustment, camera, seed, True))
        kfs, _, T_gt = real_map(camera, seed, False)
        errors["initial"].append(free_centre_errors(kfs, T_gt))
    return errors


def test_local_ba_on_real_keyframes_matches_g2o_and_anisotropy_helps(tmp_path):
    """Same map, three solvers: pyslam's g2o LBA (octave weights), ours with the octave weights,
    ours with each keypoint's information; camera-centre errors against the ground truth."""
    import json
    import subprocess
    import sys

    code = ("import json, sys; sys.path[:0] = ['tests', '.']; import test_pyslam_real as t; "
            f"print('LBA_ERRORS', json.dumps(t.lba_errors({str(data_path(KITTI))!r}, {str(tmp_path)!r})))")
    run = subprocess.run([sys.executable, "-O", "-c", code], capture_output=True, text=True, timeout=900,
                         env=dict(os.environ, PYSLAM_USE_CPP="false"))
    lines = [line for line in run.stdout.splitlines() if line.startswith("LBA_ERRORS ")]
    assert run.returncode == 0 and lines, run.stderr[-3000:]
    e = {k: np.array(v) for k, v in json.loads(lines[-1].split(" ", 1)[1]).items()}
    summary = {k: np.round(v * 1000, 2).tolist() for k, v in e.items()}  # mm, in the failure message
    assert (e["g2o"] < 0.5 * e["initial"]).all(), summary  # pyslam's own LBA works on this map
    # the same weights: ours at least as close to the truth as pyslam's g2o after its 5 + 10 iterations
    # (measured: g2o 15.8, 12.6, 7.5 mm; ours 2.3, 5.6, 3.2 mm; initial 44, 31, 47 mm)
    assert e["ours_octave"].mean() <= e["g2o"].mean(), summary
    # each keypoint's information instead of the octave weight: closer still (measured 1.7, 2.8, 2.9 mm)
    assert e["ours_info"].mean() < 0.8 * e["ours_octave"].mean(), summary
