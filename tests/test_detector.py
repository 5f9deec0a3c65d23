"""Detector: NMS, thresholds, border margin, mask, grid spread; blank and tiny images."""
import numpy as np
import pytest

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend import SimilarityTracker
from momentba_plugin.frontend.detector import DetectorOptions, select_keypoints


def checkerboard(h=240, w=320, square=20):
    yy, xx = np.mgrid[0:h, 0:w]
    return (((yy // square + xx // square) % 2) * 200 + 28).astype(np.uint8)


def test_blank_image_gives_no_keypoints():
    tracker = SimilarityTracker("ncc")
    kps = tracker.detect(np.full((120, 160), 128, np.uint8))
    assert kps.shape == (0, 2)


def test_nms_keeps_only_the_larger_of_two_close_peaks():
    score = np.zeros((50, 50), np.float32)
    score[20, 20], score[21, 22] = 1.0, 0.8  # within radius 2
    score[40, 10] = 0.5
    kps = select_keypoints(score, score.shape, DetectorOptions(num_features=10, nms_radius=2, border=2))
    assert sorted(map(tuple, kps.tolist())) == [(10.0, 40.0), (20.0, 20.0)]


def test_border_margin_and_mask():
    rng = np.random.default_rng(0)
    score = rng.uniform(0.1, 1.0, (100, 120)).astype(np.float32)
    mask = np.ones((100, 120), bool)
    mask[:, :60] = False
    kps = select_keypoints(score, score.shape, DetectorOptions(num_features=500, nms_radius=1, border=10), mask=mask)
    assert len(kps) > 50
    assert (kps[:, 0] >= 60).all() and (kps[:, 0] <= 109).all()
    assert (kps[:, 1] >= 10).all() and (kps[:, 1] <= 89).all()


def test_mask_of_wrong_shape_is_a_config_error():
    with pytest.raises(ConfigError, match="mask"):
        select_keypoints(np.ones((10, 10), np.float32), (10, 10), DetectorOptions(), mask=np.ones((5, 5), bool))


def test_grid_spread_covers_the_image_where_top_n_would_not():
    # strong cluster in the top-left quarter, weak peaks everywhere else
    rng = np.random.default_rng(1)
    score = np.zeros((200, 200), np.float32)
    ys, xs = rng.integers(0, 200, 400), rng.integers(0, 200, 400)
    score[ys, xs] = rng.uniform(0.1, 0.2, 400)
    cy, cx = rng.integers(5, 60, 300), rng.integers(5, 60, 300)
    score[cy, cx] = rng.uniform(0.9, 1.0, 300)
    n = 100
    kps = select_keypoints(score, score.shape, DetectorOptions(num_features=n, nms_radius=1, border=0))
    assert len(kps) == n
    outside_cluster = np.mean((kps[:, 0] > 70) | (kps[:, 1] > 70))
    # the top-100 by score would all lie in the cluster (0 outside); the spread puts most elsewhere,
    # about in proportion to area (the cluster is ~8% of the image)
    assert outside_cluster > 0.6


def test_checkerboard_corners_are_found_at_the_true_corners():
    square = 20
    tracker = SimilarityTracker("ncc", num_features=200)
    kps = tracker.detect(checkerboard(square=square))
    assert len(kps) >= 100
    # distance to the nearest true corner (square edges meet between pixels k*square-1 and k*square)
    d = np.abs((kps + 0.5) / square - np.rint((kps + 0.5) / square)) * square
    # integer keypoints of a 5x5 min-eigenvalue map sit within ~2 px of the corner; random ones ~7 px
    assert np.median(np.hypot(d[:, 0], d[:, 1])) <= 2.5


def test_num_features_is_respected_and_negative_rejected():
    tracker = SimilarityTracker("ncc", num_features=30)
    assert len(tracker.detect(checkerboard())) == 30
    with pytest.raises(ConfigError, match="num_features"):
        SimilarityTracker("ncc", num_features=-1)


def test_tiny_and_odd_images():
    tracker = SimilarityTracker("ncc")
    with pytest.raises(ConfigError, match="too small"):
        tracker.detect(np.zeros((4, 4), np.uint8))
    kps = tracker.detect(checkerboard(24, 24, 6))  # tiny but valid: the border margin may leave nothing
    assert kps.ndim == 2 and kps.shape[1] == 2
