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
    kps, des = tracker.detectAndCompute(img)
    ref = np.array([k.pt for k in kps], dtype=np.float32)
    res = tracker.track(img, shifted, ref, des)  # e7a0628's call, without the masks
    assert res.kps_cur.dtype == res.kps_ref.dtype == np.float32 and np.array_equal(res.kps_ref, ref)
    assert res.idxs_ref.dtype == res.idxs_cur.dtype == np.int64 and len(res.idxs_ref) == len(res.idxs_cur)
    np.testing.assert_array_equal(res.kps_ref_matched, res.kps_ref[res.idxs_ref])
    np.testing.assert_array_equal(res.kps_cur_matched, res.kps_cur[res.idxs_cur])
    assert len(res.idxs_ref) > 0.8 * len(ref)
    assert np.median(np.linalg.norm(res.kps_cur_matched - res.kps_ref_matched - SHIFT, axis=1)) < 0.1
    assert res.cov_cur.shape == (len(res.idxs_ref), 2, 2)
    assert res.des_cur.shape == (len(res.kps_cur), des.shape[1])


def test_track_tops_up_to_num_features_away_from_the_tracks(tracker, images):
    """pyslam's main_vo.py tracks the returned kps_cur next and re-detects only for its LK tracker:
    the tracker itself keeps num_features points, new ones a patch away from every track."""
    img, shifted = images
    kps, _ = tracker.detectAndCompute(img)
    few = np.array([k.pt for k in kps[:20]], dtype=np.float32)
    res = tracker.track(img, shifted, few, None)
    n = len(res.idxs_cur)
    assert n > 15 and len(res.kps_cur) > n
    assert len(res.kps_cur) <= tracker.num_features
    new, tracked = res.kps_cur[n:], res.kps_cur[:n]
    gap = np.linalg.norm(new[:, None] - tracked[None], axis=2).min()
    assert gap > tracker.keypoint_size
    # the next step tracks all of them (what main_vo.py does with kps_cur)
    again = tracker.track(shifted, shifted, res.kps_cur, res.des_cur)
    assert len(again.idxs_ref) > 0.8 * len(res.kps_cur)


def test_track_masks(tracker, images):
    """mask_ref: reference points outside are not tracked; mask_cur: no track or new point outside."""
    img, shifted = images
    kps, _ = tracker.detectAndCompute(img)
    ref = np.array([k.pt for k in kps], dtype=np.float32)
    left = np.zeros(img.shape[:2], np.uint8)
    left[:, : img.shape[1] // 2] = 1
    res = tracker.track(img, shifted, ref, None, mask_ref=left)
    assert len(res.idxs_ref) > 0 and (res.kps_ref_matched[:, 0] <= img.shape[1] // 2).all()
    res = tracker.track(img, shifted, ref, None, mask_cur=left)
    assert (np.rint(res.kps_cur[:, 0]) < img.shape[1] // 2).all()
    with pytest.raises(ConfigError, match="mask_cur: expected a mask of the image's shape"):
        tracker.track(img, shifted, ref, None, mask_cur=left[:10])


def test_bad_inputs_are_named(tracker, images):
    img, shifted = images
    bad = np.array([[10.0, 20.0], [np.nan, 5.0]], dtype=np.float32)
    with pytest.raises(ConfigError, match="kps_ref: 1 of 2 keypoints are not finite"):
        tracker.track(img, shifted, bad, None)
    with pytest.raises(ConfigError, match="kps_ref: expected keypoints of shape"):
        tracker.track(img, shifted, np.zeros((4, 3), np.float32), None)
    with pytest.raises(ConfigError, match=r"image_ref is \(144, 192\) and image_cur \(100, 192\)"):
        tracker.track(img, shifted[:100], np.zeros((0, 2), np.float32), None)
    with pytest.raises(ConfigError, match="detectAndCompute image: expected a numpy image"):
        tracker.detectAndCompute(None)
    with pytest.raises(ConfigError, match="detectAndCompute mask"):
        tracker.detectAndCompute(img, mask=np.ones((5, 5), np.uint8))
    des = np.ones((3, 81), np.float32)
    with pytest.raises(ConfigError, match="des2: descriptors contain NaN"):
        DescriptorMatcher(0.8).match(None, None, des, np.full((3, 81), np.nan, np.float32))
    with pytest.raises(ConfigError, match="des1 has 81 columns and des2 64"):
        DescriptorMatcher(0.8).match(None, None, des, np.ones((3, 64), np.float32))


def test_types_are_enum_members_with_names(tracker):
    """pyslam prints matcher_type.name / tracker_type.name (tracking.py, visual_odometry.py) and
    compares tracker_type with its own FeatureTrackerTypes members; configs write the string."""
    for value in (tracker.tracker_type, tracker.matcher.matcher_type, tracker.matcher_type,
                  tracker.feature_manager.detector_type, tracker.feature_manager.descriptor_type):
        assert value.name == "MOMENTBA" and value == "MOMENTBA"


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
        p = p.reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x: criteria only here (4.11 rejects the keyword below)
            return cv2.undistortPointsIter(p, cam.K, cam.D, np.eye(3), cam.K, crit).reshape(-1, 2)
        return cv2.undistortPoints(p, cam.K, cam.D, R=np.eye(3), P=cam.K, criteria=crit).reshape(-1, 2)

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


def test_snap_moves_to_the_full_resolution_peak():
    from adapters.pyslam.keypoints import snap_to_texture_peaks

    texture = np.zeros((20, 20), np.float32)
    texture[7, 9] = 2.0  # peak at (u, v) = (9, 7), an odd column
    texture[14, 4] = 1.0
    kps = np.array([[8.0, 8.0], [4.0, 14.0], [16.0, 2.0]])
    np.testing.assert_array_equal(snap_to_texture_peaks(texture, kps, 1), [[9, 7], [4, 14], [16, 2]])
    np.testing.assert_array_equal(snap_to_texture_peaks(texture, kps, 0), kps)


def test_learned_keypoints_match_at_the_true_shift(images):
    """The learned detector scores a stride-2 grid; pyslam matches keypoints detected in each image
    independently, so with an odd shift (3 px in x) grid positions cannot correspond. After snapping
    to full-resolution texture peaks, descriptor matches sit at the true shift."""
    from adapters.pyslam.config import MOMENTBA_LEARNED

    img, shifted = images
    learned = build_tracker(**dict(MOMENTBA_LEARNED, num_features=120))
    k1, d1 = learned.detectAndCompute(img)
    k2, d2 = learned.detectAndCompute(shifted)
    m = learned.matcher.match(img, shifted, d1, d2)
    p1 = np.array([k.pt for k in k1])[m.idxs1]
    p2 = np.array([k.pt for k in k2])[m.idxs2]
    err = np.linalg.norm(p2 - p1 - SHIFT, axis=1)
    assert len(err) > 30 and (err < 0.5).mean() > 0.8


def test_weak_texture_floors_reach_the_features_pyslam_asks_for_before_initialising():
    """pyslam asks for twice num_features until it has initialised (tracking.py:
    set_double_num_features; 4000 at its default 2000). On the handheld frames (blank walls, blur;
    not a test clip) the default detector floors stop at 45-910 keypoints (ncc), which starves
    pyslam's initializer; adapters/pyslam/weak_texture.yaml's floors give 1489-2644 (measured on
    every 40th frame). Checked on four of those frames with margins below the measured spread."""
    import glob

    from adapters.pyslam.run import WEAK_TEXTURE_CONFIG, read_run_config
    from conftest import data_path

    files = sorted(glob.glob(str(data_path("handheld_unlabelled", "images") / "*.png")))
    _, options = read_run_config(WEAK_TEXTURE_CONFIG)
    default = build_tracker(**dict(MOMENTBA_NCC, num_features=4000))
    weak = build_tracker(**dict(MOMENTBA_NCC, num_features=4000, **options))
    for path in files[0:480:120]:
        image = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        n_default, n_weak = len(default.detectAndCompute(image)[0]), len(weak.detectAndCompute(image)[0])
        assert n_default < 1000 and n_weak > 1200 and n_weak > 1.5 * n_default, (path, n_default, n_weak)
