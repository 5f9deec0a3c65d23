"""adapters.pyslam.tracker / attach / config against pyslam's FeatureTracker contract.

pyslam read at luigifreda/pyslam commit e7a0628acc71469a950096fa267d9bf76d22a04f
(pyslam/local_features/feature_tracker.py: FeatureTracker, FeatureTrackingResult,
detectAndCompute, track, feature_manager pyramid arrays; feature_matcher.py: match -> idxs1,
idxs2; pyslam/slam/frame.py: how Frame unpacks cv2.KeyPoint lists). References: images with a
known shift (ground-truth correspondences), an image whose structure fixes the covariance
orientation, and OpenCV's undistortPoints (finite differences) for the undistortion Jacobian.
"""
import cv2
import numpy as np
import pytest

from adapters.pyslam import attach
from adapters.pyslam.config import MOMENTBA_NCC, build_tracker
from adapters.pyslam.tracker import DescriptorMatcher
from momentba_plugin.errors import ConfigError
from momentba_plugin.synth import render_sequence

import pyslam_contract as pc

SHIFT = np.array([3.0, 2.0])  # (dx, dy) px of the shifted copy


@pytest.fixture(scope="module")
def tracker():
    return build_tracker(**dict(MOMENTBA_NCC, num_features=120))


@pytest.fixture(scope="module")
def images():
    img = render_sequence("room", 1, seed=3, width=192, height=144, noise_sigma=0.0).render(0).image
    shifted = np.roll(img, (int(SHIFT[1]), int(SHIFT[0])), axis=(0, 1))  # content moves by +SHIFT
    return img, shifted


def test_detect_and_compute_follows_pyslam_types(tracker, images):
    img, _ = images
    kps, des = tracker.detectAndCompute(img)
    assert isinstance(kps, list) and len(kps) > 30 and all(isinstance(k, cv2.KeyPoint) for k in kps)
    assert des.dtype == np.float32 and des.shape == (len(kps), 81)
    np.testing.assert_allclose(np.linalg.norm(des, axis=1), 1.0, atol=1e-5)
    assert [k.class_id for k in kps] == list(range(len(kps)))
    # pyslam's Frame unpacking: octaves = np.uint8(kp.octave), used to index the sigma arrays
    octaves = np.uint8(np.array([k.octave for k in kps], dtype=np.float32))
    fm = tracker.feature_manager
    assert octaves.max() < fm.num_levels == len(fm.inv_level_sigmas2) == len(fm.scale_factors)
    np.testing.assert_allclose(fm.inv_level_sigmas2[octaves], 1.0)
    np.testing.assert_allclose(fm.level_sigmas2 * fm.inv_level_sigmas2, 1.0)
    det = tracker.detection_for(img)
    assert det.cov.shape == (len(kps), 2, 2) and det.cov.dtype == np.float64
    assert (np.linalg.eigvalsh(det.cov) > 0).all()
    assert tracker.detection_for(img.copy()) is None  # looked up by image object, not by content


def test_pyramid_arrays_follow_num_levels():
    t = build_tracker(**dict(MOMENTBA_NCC, num_features=10, num_levels=4, scale_factor=2.0, sigma_level0=1.5))
    fm = t.feature_manager
    np.testing.assert_allclose(fm.scale_factors, [1, 2, 4, 8])
    np.testing.assert_allclose(fm.level_sigmas2, (1.5 * np.array([1, 2, 4, 8])) ** 2)
    np.testing.assert_allclose(fm.inv_level_sigmas2, 1 / fm.level_sigmas2)
    assert t.num_levels == 4 and t.scale_factor == 2.0 and t.norm_type == cv2.NORM_L2


def test_descriptor_matching_finds_the_shift(tracker, images):
    img, shifted = images
    kps1, des1 = tracker.detectAndCompute(img)
    kps2, des2 = tracker.detectAndCompute(shifted)
    res = tracker.matcher.match(img, shifted, des1, des2, kps1, kps2)
    p1 = np.array([k.pt for k in kps1])[res.idxs1]
    p2 = np.array([k.pt for k in kps2])[res.idxs2]
    good = np.linalg.norm(p2 - p1 - SHIFT, axis=1) < 0.5
    assert len(res.idxs1) > 20 and good.mean() > 0.9
    assert len(set(res.idxs2.tolist())) == len(res.idxs2)  # one-to-one


def test_matcher_ratio_test_and_one_to_one():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((20, 16)).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    perm = rng.permutation(20)
    b = a[perm] + 0.01 * rng.standard_normal((20, 16)).astype(np.float32)
    res = DescriptorMatcher(0.8).match(None, None, a, b)
    np.testing.assert_array_equal(perm[res.idxs2], res.idxs1)
    assert len(res.idxs1) == 20
    twins = np.concatenate([b, b[:1]])  # two identical candidates for one descriptor: ambiguous
    res = DescriptorMatcher(0.8).match(None, None, a, twins)
    assert perm[0] not in res.idxs1.tolist() and len(res.idxs1) == 19
    with pytest.raises(ConfigError, match="stereo"):
        DescriptorMatcher(0.8).match(None, None, a, b, row_matching=True)


def test_track_returns_pyslam_tracking_result(tracker, images):
    img, shifted = images
    kps, _ = tracker.detectAndCompute(img)
    ref = np.array([k.pt for k in kps], dtype=np.float32)
    res = tracker.track(img, shifted, ref, None)
    assert res.kps_cur.dtype == np.float32 and res.kps_cur.shape == res.kps_ref.shape == (len(res.idxs_ref), 2)
    assert res.idxs_ref.dtype == np.int64 and np.array_equal(res.kps_ref_matched, ref[res.idxs_ref])
    np.testing.assert_array_equal(res.kps_ref_matched, res.kps_ref)
    np.testing.assert_array_equal(res.kps_cur_matched, res.kps_cur[res.idxs_cur])
    assert len(res.idxs_ref) > 0.8 * len(ref)
    assert np.median(np.linalg.norm(res.kps_cur - res.kps_ref - SHIFT, axis=1)) < 0.1
    assert res.cov_cur.shape == (len(res.idxs_ref), 2, 2)


def test_self_similarity_covariance_is_long_along_edges():
    """Non-repeating vertical stripes (a random profile along x) plus faint texture along y: every
    patch is pinned down far better in x than in y, so the covariance's major axis is vertical."""
    rng = np.random.default_rng(1)
    profile = cv2.GaussianBlur(rng.uniform(0, 1, (1, 160)), (0, 0), 1.5)[0]
    y = np.arange(120)[:, None]
    img = 0.2 + 0.6 * (profile - profile.min()) / np.ptp(profile) + 0.03 * np.sin(2 * np.pi * y / 37.0)
    img = (np.clip(np.broadcast_to(img, (120, 160)), 0, 1) * 255).astype(np.uint8)
    t = build_tracker(**dict(MOMENTBA_NCC, num_features=60))
    kps, _ = t.detectAndCompute(img)
    cov = t.detection_for(img).cov
    assert len(kps) > 10
    assert np.mean(cov[:, 1, 1] > 4 * cov[:, 0, 0]) > 0.9


def numeric_undistortion_jacobian(cam, uv, h=1e-3):
    """Central differences of OpenCV's iterative undistortion run to convergence."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)

    def und(p):
        return cv2.undistortPoints(p.reshape(-1, 1, 2), cam.K, cam.D, R=np.eye(3), P=cam.K, criteria=crit).reshape(-1, 2)

    J = np.zeros((len(uv), 2, 2))
    for k in range(2):
        d = np.zeros(2)
        d[k] = h
        J[:, :, k] = (und(uv + d) - und(uv - d)) / (2 * h)
    return J


def test_frame_covariances_are_expressed_in_undistorted_pixels(tracker, images):
    img, _ = images
    cam = pc.Camera(100.0, 100.0, 95.5, 71.5, 192, 144, D=(-0.25, 0.08, 0.001, -0.002, 0.0))
    pc.FeatureTrackerShared.set_feature_tracker(tracker)
    frame = pc.Frame(cam, img)  # pyslam's unpacking drops class_id; attach finds the rows again
    det = tracker.detection_for(img)
    assert attach.attach_detection(frame, det)
    J = numeric_undistortion_jacobian(cam, frame.kps.astype(np.float64))
    expected = J @ det.cov @ np.swapaxes(J, 1, 2)
    np.testing.assert_allclose(frame.kps_cov, expected, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(frame.kps_info @ frame.kps_cov, np.broadcast_to(np.eye(2), expected.shape), atol=1e-8)
    kf = pc.KeyFrame(frame, kid=0)
    attach.copy_to_keyframe(kf, frame)
    assert kf.kps_cov is frame.kps_cov and kf.kps_info is frame.kps_info


def test_attach_refuses_a_detection_of_other_keypoints(tracker, images, caplog):
    img, shifted = images
    cam = pc.Camera(100.0, 100.0, 95.5, 71.5, 192, 144)
    pc.FeatureTrackerShared.set_feature_tracker(tracker)
    frame = pc.Frame(cam, img)
    tracker.detectAndCompute(shifted)
    assert not attach.attach_detection(frame, tracker.detection_for(shifted))
    assert frame.kps_cov is None and "do not match" in caplog.text


def test_build_tracker_rejects_unknown_keys():
    with pytest.raises(ConfigError, match="unknown key 'nfeatures'"):
        build_tracker(**dict(MOMENTBA_NCC, nfeatures=10))
    t = build_tracker(**dict(MOMENTBA_NCC, num_features=10, tau=0.05, search_radius=12))
    assert t.similarity.tau == 0.05 and t.similarity.options.search_radius == 12


def test_double_num_features(tracker):
    n = tracker.num_features
    tracker.set_double_num_features()
    assert tracker.num_features == 2 * n
    tracker.set_normal_num_features()
    assert tracker.num_features == n


def test_learned_config_tracks_with_the_shipped_weights(images):
    """MOMENTBA_LEARNED (the shipped network) behind pyslam's interface: unit float32 descriptors
    of the network's width, and tracks that recover the known shift."""
    from adapters.pyslam.config import MOMENTBA_LEARNED

    img, shifted = images
    learned = build_tracker(**dict(MOMENTBA_LEARNED, num_features=120))
    kps, des = learned.detectAndCompute(img)
    assert len(kps) > 30 and des.dtype == np.float32 and des.shape[0] == len(kps)
    np.testing.assert_allclose(np.linalg.norm(des, axis=1), 1.0, atol=1e-5)
    res = learned.track(img, shifted, np.array([k.pt for k in kps]), des)
    err = np.linalg.norm(res.kps_cur_matched - res.kps_ref_matched - SHIFT, axis=1)
    assert len(res.idxs_ref) > 0.7 * len(kps) and (err < 1.0).mean() > 0.9
