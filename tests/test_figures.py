"""The evaluation's figures: what they compute checked against closed forms (alignment, per-pair
rotation error, ellipse axes, calibration of Gaussian errors), and that each PNG is drawn."""
import cv2
import numpy as np
import pytest

from momentba_plugin.evaluation import figures
from momentba_plugin.geometry.lie import so3_exp


def _trajectory(n=40, seed=0):
    """T_wc (n, 4, 4): a curve that extends 4 m along x, 2 m along z and 0.1 m along y."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.stack([4 * s, 0.1 * np.sin(5 * s), 2 * s ** 2], 1)
    for k in range(n):
        T[k, :3, :3] = so3_exp(np.array([0.0, 0.3 * s[k], 0.0]) + 0.01 * rng.normal(size=3))
    return T


def _not_blank(path, min_std=10.0):
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.std() > min_std
    return img


def test_top_view_is_the_plane_of_the_two_largest_extents():
    T = _trajectory()
    assert figures.top_view_axes(T[:, :3, 3]) == (0, 2)
    assert figures.top_view_axes(T[:, :3, 3][:, [2, 0, 1]]) == (0, 1)


def test_estimate_in_another_similarity_frame_is_aligned_back_onto_the_ground_truth(tmp_path):
    gt = _trajectory()
    R = so3_exp(np.array([0.4, -1.1, 0.7]))
    idx = np.r_[0:12, 20:40]  # frames 12..19 lost
    t, scale = np.array([3.0, -1.0, 2.0]), 0.37
    est = gt[idx].copy()  # gt = Sim(3)(R, t, scale) applied to est
    est[:, :3, :3] = R.T @ gt[idx, :3, :3]
    est[:, :3, 3] = (gt[idx, :3, 3] - t) @ R / scale
    aligned, frames, s = figures.aligned_estimate(gt, est, idx)
    np.testing.assert_array_equal(frames, idx)
    np.testing.assert_allclose(aligned[:, :3, 3], gt[idx, :3, 3], atol=1e-9)
    np.testing.assert_allclose(aligned[:, :3, :3], gt[idx, :3, :3], atol=1e-9)
    assert s == pytest.approx(scale)
    gt_nan = gt.copy()
    gt_nan[idx[2:]] = np.nan  # 2 frames with ground truth: no unique alignment
    assert figures.aligned_estimate(gt_nan, est, idx) is None
    path = figures.plot_trajectories(gt, [("sim3 copy", est, idx), ("two poses", est[:2], idx[:2])], tmp_path / "t.png")
    _not_blank(path)


def test_r_rel_per_frame_is_the_rotation_added_to_one_relative_motion(tmp_path):
    """Poses 25.. turned by 2 deg about a world axis: only the motion 24 -> 25 changes, by 2 deg (a
    rotation error does not depend on the alignment, which turns every pose alike)."""
    gt = _trajectory()
    est = gt.copy()
    kick = np.eye(4)
    kick[:3, :3] = so3_exp(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * np.deg2rad(2.0))
    est[25:] = kick @ gt[25:]
    frames, r = figures.r_rel_series(gt, est, np.arange(len(gt)))
    np.testing.assert_array_equal(frames, np.arange(1, len(gt)))
    assert r[frames == 25][0] == pytest.approx(2.0, abs=1e-9)
    assert np.all(r[frames != 25] < 1e-9)
    _not_blank(figures.plot_r_rel_per_frame(gt, [("kicked", est, np.arange(len(gt)))], tmp_path / "r.png"))


def test_ellipse_axes_are_the_95_percent_contour():
    c, s = np.cos(np.deg2rad(30)), np.sin(np.deg2rad(30))
    V = np.array([[c, -s], [s, c]])
    cov = np.stack([np.diag([9.0, 1.0]), V @ np.diag([4.0, 0.25]) @ V.T])
    major, minor, angle = figures.ellipse_axes(cov)
    np.testing.assert_allclose(major, np.sqrt(5.991 * np.array([9.0, 4.0])))
    np.testing.assert_allclose(minor, np.sqrt(5.991 * np.array([1.0, 0.25])))
    assert np.mod(angle[0], 180) == pytest.approx(0, abs=1e-6) and np.mod(angle[1], 180) == pytest.approx(30)
    # a point on the drawn contour has Mahalanobis distance^2 5.991 (95 % of a 2-D Gaussian: 1 - e^(-5.991/2))
    p = major[1] * np.array([np.cos(np.deg2rad(angle[1])), np.sin(np.deg2rad(angle[1]))])
    assert p @ np.linalg.inv(cov[1]) @ p == pytest.approx(5.991)
    assert 1 - np.exp(-5.991 / 2) == pytest.approx(0.95, abs=1e-4)


def test_visible_scale_is_round_and_makes_the_median_ellipse_visible():
    tiny = np.tile(np.eye(2) * 0.3, (50, 1, 1))
    k = figures.visible_scale(tiny, 640)
    assert k in (1, 2, 5, 10, 20, 50) and k * np.sqrt(5.991 * 0.3) >= 0.006 * 640
    assert k / 2.5 * np.sqrt(5.991 * 0.3) < 0.006 * 640  # the next smaller round factor would not do
    assert figures.visible_scale(np.tile(np.eye(2) * 400, (5, 1, 1)), 640) == 1


def test_calibration_bins_of_gaussian_errors_follow_y_equals_x(tmp_path):
    """Errors drawn from N(0, Σ) with Σ's size spread over two decades: in every bin the RMS error per
    axis is the predicted sigma (2000 matches a bin: the RMS is within ~2 % at 1 sigma; 8 % allowed)."""
    rng = np.random.default_rng(3)
    n = 20_000
    lam = np.exp(rng.uniform(np.log(0.05), np.log(5.0), (n, 2)))
    theta = rng.uniform(0, np.pi, n)
    V = np.stack([np.stack([np.cos(theta), -np.sin(theta)], 1), np.stack([np.sin(theta), np.cos(theta)], 1)], 1)
    cov = V @ (lam[:, :, None] * np.eye(2)) @ np.swapaxes(V, 1, 2)
    err = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, 2)))
    err[:5] = np.nan  # no truth: left out
    b = figures.calibration_bins(cov, err, bins=10)
    assert b["count"].sum() == n - 5 and len(b["sigma"]) == 10
    np.testing.assert_allclose(b["rms"], b["sigma"], rtol=0.08)
    assert np.all(np.diff(b["sigma"]) > 0)
    # over-confident covariances (4x too small) put every bin a factor 2 above the line
    b4 = figures.calibration_bins(cov / 4, err, bins=10)
    np.testing.assert_allclose(b4["rms"] / b4["sigma"], 2.0, rtol=0.08)
    _not_blank(figures.plot_calibration([("gaussian", cov, err), ("4x too small", cov / 4, err)], tmp_path / "c.png"))


def test_ellipses_are_drawn_coloured_by_class_or_anisotropy(tmp_path):
    rng = np.random.default_rng(1)
    image = (rng.uniform(60, 200, (120, 160))).astype(np.uint8)
    kps = rng.uniform(10, 150, (30, 2))
    cov = np.tile(np.diag([4.0, 1.0]), (30, 1, 1))
    labels = np.array([1, 2, 3, -2, 0] * 6)
    a = figures.plot_covariance_ellipses(image, kps, cov, tmp_path / "a.png", scale=2, labels=labels, title="by class")
    b = figures.plot_covariance_ellipses(image, kps, cov, tmp_path / "b.png", scale=2, title="by anisotropy")
    for path in (a, b):
        img = cv2.imread(str(path))
        assert img is not None and img.shape[1] > 500
    colour = cv2.imread(str(a)).astype(int)
    assert (np.abs(colour[..., 2] - colour[..., 1]) > 80).any()  # coloured ellipses over the grey frame


def test_training_curve_of_both_log_layouts_and_a_log_without_header(tmp_path):
    from importlib import resources

    from momentba_plugin.errors import ConfigError

    weights = resources.files("momentba_plugin.weights")
    for name, log in (("default", weights / "training_log.txt"), ("separable", weights / "separable" / "training_log.txt")):
        columns = figures.read_training_log(log)
        assert columns["step"][-1] == 2400 and len(columns["step"]) == 48
        assert (0 <= columns["acc3"]).all() and (columns["acc3"] <= 1).all()
        img = cv2.imread(str(figures.plot_training_curve(log, tmp_path / f"{name}.png")))
        assert img is not None and img.shape[1] > 600 and img.std() > 5  # drawn, not blank
    assert "tau_cov" in figures.read_training_log(weights / "separable" / "training_log.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("50 1.0 2.0\n")
    with pytest.raises(ConfigError, match="header"):
        figures.read_training_log(bad)
    bad.write_text("# step loss ce\n50 1.0\n")
    with pytest.raises(ConfigError, match="3 columns"):
        figures.read_training_log(bad)
