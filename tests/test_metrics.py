"""metrics.py against independent references: closed-form Umeyama and KITTI cases, a literal
transcription of the KITTI devkit loop, and evo's own API (live) on real and random trajectories."""
import copy
import math

import numpy as np
import pytest

from momentba_plugin.errors import ConfigError, DatasetError, GeometryError
from momentba_plugin.geometry.lie import make_pose, se3_exp, so3_exp
from momentba_plugin.metrics import (STAT_KEYS, align_trajectory, ate, kitti_segment_metric, rpe,
                                     umeyama_alignment)
from conftest import data_path

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo.core import sync as evo_sync  # noqa: E402
from evo.core.trajectory import PosePath3D  # noqa: E402
from evo.tools import file_interface  # noqa: E402

REL_TOL = 1e-6
RPE_RELATIONS = {
    "t_rel": evo_metrics.PoseRelation.translation_part,
    "r_rel": evo_metrics.PoseRelation.rotation_angle_deg,
    "r_rel_rad": evo_metrics.PoseRelation.rotation_angle_rad,
}


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------
def random_walk(rng, n, step=0.5, turn=0.05):
    """Smooth random trajectory T_wc (n, 4, 4): velocity and angular velocity drift slowly."""
    v = step * np.array([0.0, 0.0, 1.0]) + np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0)
    w = np.cumsum(rng.normal(0, turn / 5, (n, 3)), axis=0) * 0.2
    T = np.empty((n, 4, 4))
    T[0] = np.eye(4)
    for k in range(1, n):  # test-side construction, not the code under test
        T[k] = T[k - 1] @ make_pose(so3_exp(w[k]), v[k])
    return T


def random_sim3(rng):
    return so3_exp(rng.normal(0, 1.0, 3)), rng.normal(0, 5.0, 3), float(rng.uniform(0.2, 3.0))


def noisy_estimate(rng, gt, sigma_t=0.02, sigma_r=0.005):
    """gt perturbed per pose, then moved by a random Sim(3) (what a monocular VO returns)."""
    noise = se3_exp(np.concatenate([rng.normal(0, sigma_t, (len(gt), 3)), rng.normal(0, sigma_r, (len(gt), 3))], 1))
    est = gt @ noise
    R, t, s = random_sim3(rng)
    out = est.copy()
    out[:, :3, :3] = R @ est[:, :3, :3]
    out[:, :3, 3] = s * est[:, :3, 3] @ R.T + t
    return out


def evo_align(ref, est, align):
    est = copy.deepcopy(est)
    if align != "none":
        est.align(ref, correct_scale=(align == "sim3"))
    return est


def evo_rpe_stats(ref, est, relation, delta, align):
    metric = evo_metrics.RPE(relation, delta, evo_metrics.Unit.frames, all_pairs=False)
    metric.process_data((ref, evo_align(ref, est, align)))
    return metric.get_all_statistics(), len(metric.error)


def evo_ape_stats(ref, est, align):
    metric = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    metric.process_data((ref, evo_align(ref, est, align)))
    return metric.get_all_statistics()


def assert_stats_close(ours, theirs, what):
    for k in STAT_KEYS:
        assert ours[k] == pytest.approx(theirs[k], rel=REL_TOL, abs=0), f"{what} {k}: {ours[k]} vs evo {theirs[k]}"


def assert_matches_evo(gt, est, evo_ref, evo_est, delta, align):
    ours = rpe(gt, est, delta=delta, align=align)
    for key, relation in RPE_RELATIONS.items():
        theirs, n = evo_rpe_stats(evo_ref, evo_est, relation, delta, align)
        assert ours["pairs"] == n
        assert_stats_close(ours[key], theirs, f"RPE {key} (delta {delta}, {align})")
    assert_stats_close(ate(gt, est, align=align), evo_ape_stats(evo_ref, evo_est, align), f"ATE ({align})")


# --------------------------------------------------------------------------------------------------
# Umeyama
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_known_sim3(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(0, 3.0, (50, 3))
    R, t, s = random_sim3(rng)
    dst = s * src @ R.T + t
    R_hat, t_hat, s_hat = umeyama_alignment(src, dst, with_scale=True)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-11)
    assert s_hat == pytest.approx(s, rel=1e-12)
    # without scale on rigidly moved points: exact too, s = 1
    R_hat, t_hat, s_hat = umeyama_alignment(src, src @ R.T + t, with_scale=False)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-11)
    assert s_hat == 1.0


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(7)
    src = rng.normal(0, 1.0, (30, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # mirror image: best proper rotation, not the mirror
    R, _, _ = umeyama_alignment(src, dst, with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_umeyama_degenerate_and_bad_shapes():
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(GeometryError, match="degenerate"):
        umeyama_alignment(np.zeros((10, 3)), line, with_scale=True)
    with pytest.raises(GeometryError, match=r"\(N, 3\)"):
        umeyama_alignment(np.zeros((10, 3)), np.zeros((9, 3)), with_scale=True)


def test_sim3_alignment_undoes_a_known_sim3():
    rng = np.random.default_rng(3)
    gt = random_walk(rng, 200)
    R, t, s = random_sim3(rng)
    est = gt.copy()
    est[:, :3, :3] = R @ gt[:, :3, :3]
    est[:, :3, 3] = s * gt[:, :3, 3] @ R.T + t
    aligned, _, _, s_hat = align_trajectory(gt, est, "sim3")
    assert s_hat == pytest.approx(1.0 / s, rel=1e-10)
    np.testing.assert_allclose(aligned, gt, atol=1e-9)
    result = rpe(gt, est, delta=1, align="sim3")
    assert result["t_rel"]["max"] < 1e-9 and result["r_rel"]["max"] < 1e-6
    assert ate(gt, est)["max"] < 1e-9


def test_rpe_is_invariant_to_rigid_alignment():
    rng = np.random.default_rng(4)
    gt = random_walk(rng, 120)
    est = noisy_estimate(rng, gt)
    a, b = rpe(gt, est, delta=3, align="se3"), rpe(gt, est, delta=3, align="none")
    for key in ("t_rel", "r_rel", "r_rel_rad"):
        for k in STAT_KEYS:
            assert a[key][k] == pytest.approx(b[key][k], rel=1e-9)
    assert a["scale"] == b["scale"] == 1.0


# --------------------------------------------------------------------------------------------------
# evo, live: random trajectories
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
@pytest.mark.parametrize("delta", [1, 5])
@pytest.mark.parametrize("seed", [0, 1])
def test_random_trajectories_match_evo(seed, delta, align):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(150, 400))
    gt = random_walk(rng, n)
    est = noisy_estimate(rng, gt)
    assert_matches_evo(gt, est, PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est)), delta, align)


# --------------------------------------------------------------------------------------------------
# evo, live: its own test trajectories read with its reader (evo side) and ours (our side)
# --------------------------------------------------------------------------------------------------
def _read_evo(path):
    if path.suffix == ".csv":
        return file_interface.read_euroc_csv_trajectory(str(path))
    with open(path) as f:
        first = next(line for line in f if not line.startswith("#"))
    if len(first.split()) == 12:
        return file_interface.read_kitti_poses_file(str(path))
    return file_interface.read_tum_trajectory_file(str(path))


# every pair with Sim(3) (the paper's setting); SE(3) on the two smaller ones (evo's own loops
# over 4541 KITTI poses dominate the run time of this file)
REAL_CASES = [
    ("KITTI_00_gt.txt", "KITTI_00_ORB.txt", "sim3"),
    ("KITTI_00_gt.txt", "KITTI_00_SPTAM.txt", "sim3"),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "sim3"),
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "sim3"),
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "se3"),
    ("V102_groundtruth.csv", "V102.txt", "sim3"),
    ("V102_groundtruth.csv", "V102.txt", "se3"),
]


@pytest.mark.parametrize("gt_name,est_name,align", REAL_CASES)
def test_real_trajectories_match_evo(gt_name, est_name, align):
    from momentba_plugin.io.trajectory import associate, read_trajectory

    gt_path = data_path("trajectories", gt_name)
    est_path = data_path("trajectories", est_name)
    evo_ref, evo_est = _read_evo(gt_path), _read_evo(est_path)
    t_gt, gt = read_trajectory(gt_path)
    t_est, est = read_trajectory(est_path)
    if t_gt is not None:
        evo_ref, evo_est = evo_sync.associate_trajectories(evo_ref, evo_est, max_diff=0.01)
        i_gt, i_est = associate(t_gt, t_est, max_diff=0.01)
        gt, est = gt[i_gt], est[i_est]
        np.testing.assert_array_equal(t_gt[i_gt], evo_ref.timestamps)
    assert len(gt) == evo_ref.num_poses
    assert_matches_evo(gt, est, evo_ref, evo_est, 1, align)


# --------------------------------------------------------------------------------------------------
# KITTI devkit segment metric
# --------------------------------------------------------------------------------------------------
def straight_line(n, spacing):
    """Camera moving along +z with identity rotation, `spacing` metres per frame."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = spacing * np.arange(n)
    return T


def closed_form_segments(n, spacing, lengths, step):
    """For uniform spacing: frames spanned per length (first frame whose distance exceeds L) and
    how many start frames (multiples of `step`) leave room for them."""
    frames = {L: math.floor(L / spacing) + 1 for L in lengths}
    counts = {L: len([f for f in range(0, n, step) if f + frames[L] <= n - 1]) for L in lengths}
    return frames, counts


def test_kitti_constant_scale_error_gives_one_percent():
    n, h, lengths = 2400, 0.37, (100.0, 200.0, 400.0, 800.0)  # L/h never close to a whole number
    gt = straight_line(n, h)
    est = straight_line(n, 1.01 * h)
    result = kitti_segment_metric(gt, est, lengths=lengths, step=10)
    frames, counts = closed_form_segments(n, h, lengths, 10)
    # |E_t| = 0.01 * (distance spanned) = 0.01 * frames * h; divided by the nominal length L
    per_length = {L: 100 * 0.01 * frames[L] * h / L for L in lengths}
    for L in lengths:
        entry = result["per_length"][L]
        assert entry["segments"] == counts[L]
        assert entry["t_err_percent"] == pytest.approx(per_length[L], rel=1e-9)
        assert entry["t_err_percent"] == pytest.approx(1.0, abs=0.004)
        assert entry["r_err_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)
    overall = sum(per_length[L] * counts[L] for L in lengths) / sum(counts.values())
    assert result["segments"] == sum(counts.values())
    assert result["t_err_percent"] == pytest.approx(overall, rel=1e-9)


def test_kitti_segment_ends_strictly_beyond_the_length():
    # 1 m per frame: distances are exact integers, so a segment of L metres ends at frame f + L + 1
    # (the devkit's `dist[i] > dist[first] + len`), not at f + L where the distance equals L
    n = 60
    result = kitti_segment_metric(straight_line(n, 1.0), straight_line(n, 1.01), lengths=(10.0, 20.0), step=10)
    for L in (10, 20):
        entry = result["per_length"][float(L)]
        assert entry["segments"] == len([f for f in range(0, n, 10) if f + L + 1 <= n - 1])
        assert entry["t_err_percent"] == pytest.approx(100 * 0.01 * (L + 1) / L, rel=1e-12)


def test_kitti_constant_yaw_rate_error():
    n, h, omega, lengths = 1300, 0.37, 1e-4, (100.0, 200.0, 300.0, 400.0)
    gt = straight_line(n, h)
    est = gt.copy()
    est[:, :3, :3] = so3_exp(np.outer(omega * np.arange(n), [0.0, 1.0, 0.0]))  # yaw drifts omega/frame
    result = kitti_segment_metric(gt, est, lengths=lengths, step=10)
    frames, counts = closed_form_segments(n, h, lengths, 10)
    for L in lengths:
        expected = np.rad2deg(omega * frames[L] / L) * 100  # angle omega*frames over L metres
        assert result["per_length"][L]["segments"] == counts[L]
        assert result["per_length"][L]["r_err_deg_per_100m"] == pytest.approx(expected, rel=1e-9)


def test_kitti_segments_that_do_not_fit_are_empty_not_errors():
    gt = straight_line(60, 1.0)  # 59 m: no 100 m segment fits
    result = kitti_segment_metric(gt, gt, lengths=(10.0, 100.0), step=10)
    assert result["per_length"][10.0]["segments"] > 0
    assert result["per_length"][100.0] == {"t_err_percent": pytest.approx(float("nan"), nan_ok=True),
                                          "r_err_deg_per_100m": pytest.approx(float("nan"), nan_ok=True),
                                          "segments": 0}
    none = kitti_segment_metric(gt, gt)
    assert none["segments"] == 0 and math.isnan(none["t_err_percent"]) and math.isnan(none["r_err_deg_per_100m"])


def devkit_reference(gt, est, lengths, step):
    """Literal transcription of evaluate_odometry.cpp (loops, true inverses, acos of the trace)."""
    dist = [0.0]
    for k in range(1, len(gt)):
        dist.append(dist[-1] + float(np.linalg.norm(gt[k - 1][:3, 3] - gt[k][:3, 3])))
    t_errs, r_errs = [], []
    for first in range(0, len(gt), step):
        for L in lengths:
            last = next((k for k in range(first, len(dist)) if dist[k] > dist[first] + L), -1)
            if last == -1:
                continue
            d_gt = np.linalg.inv(gt[first]) @ gt[last]
            d_est = np.linalg.inv(est[first]) @ est[last]
            E = np.linalg.inv(d_est) @ d_gt
            r_errs.append(math.acos(max(min(0.5 * (np.trace(E[:3, :3]) - 1.0), 1.0), -1.0)) / L)
            t_errs.append(float(np.linalg.norm(E[:3, 3])) / L)
    return 100 * np.mean(t_errs), 100 * np.rad2deg(np.mean(r_errs)), len(t_errs)


def test_kitti_metric_matches_devkit_transcription():
    rng = np.random.default_rng(11)
    gt = random_walk(rng, 400, step=1.0)
    est = noisy_estimate(rng, gt, sigma_t=0.05, sigma_r=0.002)
    est, _, _, _ = align_trajectory(gt, est, "sim3")
    lengths = (20.0, 50.0, 100.0, 200.0)
    t_ref, r_ref, count = devkit_reference(gt, est, lengths, 10)
    result = kitti_segment_metric(gt, est, lengths=lengths, step=10)
    assert result["segments"] == count
    assert result["t_err_percent"] == pytest.approx(t_ref, rel=1e-9)
    assert result["r_err_deg_per_100m"] == pytest.approx(r_ref, rel=1e-7)


def test_kitti_metric_on_kitti_00_orb_reproduces_published_numbers():
    from momentba_plugin.io.trajectory import read_trajectory

    _, gt = read_trajectory(data_path("trajectories", "KITTI_00_gt.txt"))
    _, est = read_trajectory(data_path("trajectories", "KITTI_00_ORB.txt"))
    result = kitti_segment_metric(gt, est)
    assert all(result["per_length"][L]["segments"] > 0 for L in result["per_length"])
    # evo's KITTI_00_ORB is a stereo ORB-SLAM2 run: the ORB-SLAM2 paper (Mur-Artal & Tardos 2017,
    # Table II) reports 0.70 % and 0.25 deg/100 m for sequence 00 with the devkit
    assert result["t_err_percent"] == pytest.approx(0.70, abs=0.005)
    assert result["r_err_deg_per_100m"] == pytest.approx(0.25, abs=0.005)


# --------------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------------
def test_bad_input_is_reported():
    rng = np.random.default_rng(5)
    gt = random_walk(rng, 20)
    with pytest.raises(DatasetError, match=r"shape \(N, 4, 4\)"):
        rpe(gt[:, :3, :], gt)
    with pytest.raises(DatasetError, match="20 poses but estimate has 19"):
        rpe(gt, gt[:-1])
    nan = gt.copy()
    nan[7, 0, 3] = np.nan
    with pytest.raises(DatasetError, match="NaN.*index 7"):
        ate(gt, nan)
    scaled = gt.copy()
    scaled[3, :3, :3] *= 1.1
    with pytest.raises(DatasetError, match="not rigid.*index 3"):
        rpe(scaled, gt)
    with pytest.raises(DatasetError, match="at least 21 poses, got 20"):
        rpe(gt, gt, delta=20)
    with pytest.raises(ConfigError, match="delta"):
        rpe(gt, gt, delta=0)
    with pytest.raises(ConfigError, match="delta"):
        rpe(gt, gt, delta=1.5)
    with pytest.raises(ConfigError, match="align"):
        rpe(gt, gt, align="sim2")
    with pytest.raises(DatasetError, match="empty"):
        ate(gt[:0], gt[:0])
    still = np.tile(np.eye(4), (20, 1, 1))
    with pytest.raises(DatasetError, match="cannot sim3-align"):
        rpe(gt, still)
    with pytest.raises(ConfigError, match="lengths"):
        kitti_segment_metric(gt, gt, lengths=(-1.0,))
