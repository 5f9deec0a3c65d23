"""SimilarityTracker (ncc), ORB and LK front-ends: known shifts, result contract, bad input.

Ground truth is geometric: images shifted by a known integer translation (np.roll of a procedural
texture, cropped so no wrapped pixel is used), so every true match is p + shift exactly.
"""
import cv2
import numpy as np
import pytest

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend import LKFrontend, OrbFrontend, SimilarityTracker, TrackResult, make_frontend
from momentba_plugin.frontend.correlation import correlate, correlate_windows, make_windows, sample_descriptors
from momentba_plugin.frontend.image import to_grey_float32
from momentba_plugin.frontend.windows import PaddedMap

pytestmark = pytest.mark.numerics  # float32 correlations: make test-isa re-runs them on SSE-only code paths


def texture(h, w, seed):
    """Blurred white noise, 0..1: rich and nowhere periodic, so every true match is unambiguous."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 2.0)
    return np.clip(0.5 + img / (6 * img.std()), 0, 1)


def shifted_pair(shift, h=240, w=320, seed=3):
    """(A, B) uint8 with B(x + shift) = A(x), shift = (du, dv) integer px."""
    big = texture(h + 160, w + 160, seed)
    du, dv = shift
    a = big[80:80 + h, 80:80 + w]
    b = big[80 - dv:80 - dv + h, 80 - du:80 - du + w]
    return (a * 255).astype(np.uint8), (b * 255).astype(np.uint8)


def inside(kps, shift, h=240, w=320, margin=12):
    q = kps + shift
    return (q[:, 0] > margin) & (q[:, 0] < w - 1 - margin) & (q[:, 1] > margin) & (q[:, 1] < h - 1 - margin)


# --- image conversion ---------------------------------------------------------------------------
def test_dtype_and_channel_conversion_agree():
    rng = np.random.default_rng(0)
    g8 = rng.integers(0, 256, (20, 30)).astype(np.uint8)
    ref = g8 / 255.0
    np.testing.assert_allclose(to_grey_float32(g8), ref, atol=1e-6)
    np.testing.assert_allclose(to_grey_float32(g8.astype(np.uint16) * 257), ref, atol=1e-6)
    np.testing.assert_allclose(to_grey_float32(g8.astype(np.float64)), ref, atol=1e-6)  # 0..255 floats
    np.testing.assert_allclose(to_grey_float32(ref), ref, atol=1e-6)  # 0..1 floats
    np.testing.assert_allclose(to_grey_float32(np.dstack([g8] * 3)), ref, atol=2e-3)
    np.testing.assert_allclose(to_grey_float32(np.dstack([g8] * 3 + [g8])), ref, atol=2e-3)
    np.testing.assert_allclose(to_grey_float32(g8[:, :, None]), ref, atol=1e-6)


@pytest.mark.parametrize("bad, match", [
    (np.zeros((10, 10, 2), np.uint8), "channels"),
    (np.zeros((2, 10, 10, 3), np.uint8), "2-D grey or 3-D"),
    (np.zeros((10, 10), np.int32), "dtype"),
    (np.zeros((5, 40), np.uint8), "too small"),
    (np.full((10, 10), np.nan), "NaN"),
    ([[1, 2], [3, 4]], "numpy array"),
])
def test_bad_images_raise_config_errors(bad, match):
    with pytest.raises(ConfigError, match=match):
        to_grey_float32(bad, "img")


# --- correlation windows (closed form) ----------------------------------------------------------
def test_correlation_windows_interpolate_a_linear_descriptor_exactly():
    h, w, H, W = 60, 80, 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    desc = np.stack([2.0 * xx, 2.0 * yy, np.ones_like(xx)], -1).reshape(-1, 3).astype(np.float32)
    centres = np.array([[50.3, 40.7], [2.0, 3.0]])
    win = make_windows(centres, 5, 2, (h, w), (H, W))
    rx = correlate(desc, np.tile(np.float32([1, 0, 0]), (2, 1)), win)
    ry = correlate(desc, np.tile(np.float32([0, 1, 0]), (2, 1)), win)
    origin = np.rint(centres)
    xs = origin[0, 0] + np.arange(-5, 6)
    ys = origin[0, 1] + np.arange(-5, 6)
    np.testing.assert_allclose(rx[0], np.tile(xs, (11, 1)), atol=1e-4)  # image x of each cell
    np.testing.assert_allclose(ry[0], np.tile(ys[:, None], (1, 11)), atol=1e-4)
    # window 2 is cut by the image border: cells left of x = 0 or above y = 0 are invalid
    assert not win.valid[1][:, :3].any() and win.valid[1][2:, 3:].all() and not win.valid[1][:2].any()
    s = sample_descriptors(desc, np.array([[10.5, 7.25]]), 2, (h, w))
    v = np.array([10.5, 7.25, 1.0])
    np.testing.assert_allclose(s[0], v / np.linalg.norm(v), atol=1e-5)


@pytest.mark.parametrize("stride, radius", [(2, 20), (2, 7), (3, 5), (1, 4)])
def test_fast_correlation_equals_the_training_path(stride, radius):
    rng = np.random.default_rng(stride * 10 + radius)
    h, w, D = 30, 40, 5
    desc = rng.standard_normal((h * w, D)).astype(np.float32)
    H, W = h * stride, w * stride
    centres = np.c_[rng.uniform(-25, W + 25, 60), rng.uniform(-25, H + 25, 60)]  # some windows off the image
    ref = rng.standard_normal((60, D)).astype(np.float32)
    win = make_windows(centres, radius, stride, (h, w), (H, W))
    resp, valid = correlate_windows(PaddedMap(desc.reshape(h, w, D), "edge"), ref, centres, radius, stride, (H, W))
    np.testing.assert_allclose(resp, correlate(desc, ref, win), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(valid, win.valid)


@pytest.mark.parametrize("channels", [(), (3,), (1,)])
def test_padded_map_windows_equal_clipped_indexing(channels):
    rng = np.random.default_rng(2)
    a = rng.standard_normal((13, 17) + channels).astype(np.float32)
    origin = np.array([[0, 0], [-3, 2], [10, 9], [15, -4], [-40, 50], [100, -100], [5, 5]])
    for size in (4, 9, 2):  # the border grows once, then is reused
        edge = PaddedMap(a, "edge").windows(origin, size)
        zero = PaddedMap(a, "zero").windows(origin, size)
        assert edge.shape == (len(origin), size, size) + channels
        for o, e, z in zip(origin, edge, zero):
            ys, xs = o[1] + np.arange(size), o[0] + np.arange(size)
            np.testing.assert_array_equal(e, a[np.clip(ys, 0, 12)][:, np.clip(xs, 0, 16)])
            inside = ((ys >= 0) & (ys < 13))[:, None] & ((xs >= 0) & (xs < 17))[None, :]
            np.testing.assert_array_equal(z[inside], a[np.clip(ys, 0, 12)][:, np.clip(xs, 0, 16)][inside])
            assert (z[~inside] == 0).all()


def test_tracker_runs_with_its_thread_count_and_restores_the_caller_s(monkeypatch):
    import torch

    tracker = SimilarityTracker("ncc", num_features=50, threads=1)
    seen = []
    real = tracker.backend.responses
    monkeypatch.setattr(tracker.backend, "responses", lambda *a: seen.append(torch.get_num_threads()) or real(*a))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        a, b = shifted_pair((1, 0))
        tracker.track(a, b, tracker.detect(a))
        assert seen and set(seen) == {1} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


# --- ncc tracker --------------------------------------------------------------------------------
@pytest.mark.parametrize("options", [{}, {"inner_coarse_radius": 6}])  # also the smaller level-1 window
@pytest.mark.parametrize("shift", [(3, -2), (-37, 41)])
def test_ncc_tracks_known_shifts_small_and_coarse_to_fine(shift, options):
    a, b = shifted_pair(shift)
    tracker = SimilarityTracker("ncc", num_features=300, **options)
    kps = tracker.detect(a)
    kps = kps[inside(kps, shift)]
    res = tracker.track(a, b, kps)
    assert isinstance(res, TrackResult) and len(res) == len(kps)
    err = np.linalg.norm(res.kps - (kps + shift), axis=1)
    assert res.valid.mean() > 0.7
    assert np.mean(err[res.valid] <= 0.5) > 0.95
    assert np.median(err[res.valid]) < 0.2


def test_ncc_with_four_levels_tracks_a_shift_over_50_px_on_both_axes():
    shift = (64, -52)  # lost by the default 3 levels x radius 12 (docs/frontend-and-training.md)
    a, b = shifted_pair(shift, h=480, w=640)
    tracker = SimilarityTracker("ncc", num_features=300, levels=4, coarse_radius=8)
    kps = tracker.detect(a)
    kps = kps[inside(kps, shift, h=480, w=640)]
    res = tracker.track(a, b, kps)
    err = np.linalg.norm(res.kps - (kps + shift), axis=1)
    assert res.valid.mean() > 0.9
    assert np.mean(err[res.valid] <= 0.5) > 0.95


def test_prediction_moves_the_search_window():
    shift = (70, 0)  # beyond the coarse-to-fine reach without a prediction is not needed: predict it
    a, b = shifted_pair(shift)
    tracker = SimilarityTracker("ncc", num_features=200, levels=1)
    kps = tracker.detect(a)
    kps = kps[inside(kps, shift)]
    res = tracker.track(a, b, kps, predicted=kps + [68.0, 1.5])
    err = np.linalg.norm(res.kps - (kps + shift), axis=1)
    assert np.mean(err[res.valid] <= 0.5) > 0.95 and res.valid.mean() > 0.7
    res_no = tracker.track(a, b, kps)  # a 41x41 window at the old place cannot contain the match
    assert np.mean(np.linalg.norm(res_no.kps - (kps + shift), axis=1)[res_no.valid] <= 0.5) < 0.2


def test_result_contract_shapes_dtypes_and_spd_covariances():
    a, b = shifted_pair((2, 1))
    tracker = SimilarityTracker("ncc", num_features=100, search_radius=10)
    kps = tracker.detect(a)
    res = tracker.track(a, b, kps)
    n = len(kps)
    assert res.kps.shape == (n, 2) and res.valid.shape == (n,) and res.valid.dtype == bool
    assert res.cov.shape == (n, 2, 2) and res.response.shape == (n, 21, 21) and res.score.shape == (n,)
    assert np.isfinite(res.cov).all() and np.isfinite(res.kps).all() and np.isfinite(res.response).all()
    np.testing.assert_allclose(res.cov, res.cov.transpose(0, 2, 1))
    assert (np.linalg.eigvalsh(res.cov) > 0).all()
    # the response peak cell is where the match is (map position -> image position)
    peak = res.response.reshape(n, -1).argmax(1)
    cell = np.c_[peak % 21, peak // 21] - 10 + res.origin
    assert np.mean(np.linalg.norm(cell - res.kps, axis=1)[res.valid] <= 0.75) > 0.95


def test_unrelated_image_gives_mostly_invalid_tracks():
    a, _ = shifted_pair((0, 0))
    noise = np.random.default_rng(5).integers(0, 256, a.shape).astype(np.uint8)
    tracker = SimilarityTracker("ncc", num_features=200)
    res = tracker.track(a, noise, tracker.detect(a))
    assert res.valid.mean() < 0.1


def test_blank_images_and_empty_keypoints_are_valid_empty_results():
    tracker = SimilarityTracker("ncc")
    blank = np.full((120, 160), 90, np.uint8)
    empty = tracker.track(blank, blank, tracker.detect(blank))
    assert len(empty) == 0 and empty.response.shape == (0, 41, 41)
    res = tracker.track(blank, blank, np.array([[50.0, 60.0], [80.0, 30.0]]))
    assert not res.valid.any() and np.isfinite(res.cov).all() and np.isfinite(res.score).all()


def test_keypoints_at_and_beyond_the_border_do_not_crash():
    a, b = shifted_pair((1, 1))
    tracker = SimilarityTracker("ncc")
    kps = np.array([[0.0, 0.0], [1.0, 120.0], [318.0, 238.0], [319.0, 5.0], [-3.0, 50.0], [400.0, 50.0]])
    res = tracker.track(a, b, kps)
    assert np.isfinite(res.kps).all() and np.isfinite(res.cov).all() and np.isfinite(res.response).all()
    assert not res.valid[4:].any()  # outside the image: never valid


def test_bad_arguments_raise_config_errors():
    with pytest.raises(ConfigError, match="kind"):
        SimilarityTracker("sift")
    with pytest.raises(ConfigError, match="unknown option"):
        SimilarityTracker("ncc", serch_radius=5)
    with pytest.raises(ConfigError, match="covariance"):
        SimilarityTracker("ncc", covariance="diagonal")
    with pytest.raises(ConfigError, match="search_radius"):
        SimilarityTracker("ncc", search_radius=0)
    with pytest.raises(ConfigError, match="inner_coarse_radius"):
        SimilarityTracker("ncc", inner_coarse_radius=0)
    tracker = SimilarityTracker("ncc")
    a, b = shifted_pair((0, 0))
    with pytest.raises(ConfigError, match="ref_kps"):
        tracker.track(a, b, np.array([["1", "2"]]))
    with pytest.raises(ConfigError, match="predicted"):
        tracker.track(a, b, np.zeros((3, 2)) + 50, predicted=np.zeros((2, 2)))
    with pytest.raises(ConfigError, match="front-end"):
        make_frontend("surf")
    with pytest.raises(ConfigError, match="unknown option"):
        make_frontend("orb", ratioo=0.7)


def test_each_image_is_prepared_once_while_cached(monkeypatch):
    tracker = SimilarityTracker("ncc")
    calls = []
    real = tracker.backend.prepare
    monkeypatch.setattr(tracker.backend, "prepare", lambda g, l: calls.append(1) or real(g, l))
    frames = [shifted_pair((k, 0))[1] for k in range(3)]
    kps = tracker.detect(frames[0])
    for ref, cur in zip(frames, frames[1:]):  # a VO loop: each frame is cur, then ref
        tracker.track(ref, cur, kps)
    assert len(calls) == 3
    handle = tracker.prepare(frames[0])
    tracker.track(handle, handle, kps)
    assert len(calls) == 3


def test_rgb_and_uint16_inputs_track_like_grey():
    a, b = shifted_pair((4, 3))
    tracker = SimilarityTracker("ncc", num_features=100)
    kps = tracker.detect(a)
    grey = tracker.track(a, b, kps)
    rgb = tracker.track(np.dstack([a] * 3), (b.astype(np.uint16) * 257), kps)
    same = grey.valid & rgb.valid
    assert same.mean() > 0.6
    np.testing.assert_allclose(rgb.kps[same], grey.kps[same], atol=0.05)


# --- baselines ----------------------------------------------------------------------------------
def test_orb_matches_a_known_shift_with_octave_covariances():
    shift = (9, -6)
    a, b = shifted_pair(shift, 320, 400, seed=8)
    orb = OrbFrontend(500)
    kps = orb.detect(a)
    res = orb.track(a, b, kps)
    assert res.valid.sum() > 50
    err = np.linalg.norm(res.kps - (kps + shift), axis=1)[res.valid]
    assert np.mean(err <= 3.0) > 0.9  # positions of octave-k keypoints are quantised by 1.2^k
    sig = res.cov[:, 0, 0] ** 0.5
    octave = np.log(sig) / np.log(1.2)
    np.testing.assert_allclose(octave, np.rint(octave), atol=1e-9)  # sigma = 1.2^octave
    np.testing.assert_allclose(res.cov[:, 0, 1], 0.0)
    # keypoints not from detect (no stored descriptor) are described at octave 0: a valid result
    res2 = orb.track(a, b, kps + 0.25)
    assert len(res2) == len(kps) and np.isfinite(res2.kps).all() and res2.valid.sum() >= 1


def test_lk_tracks_a_known_shift():
    shift = (5, 4)
    a, b = shifted_pair(shift)
    lk = LKFrontend(300)
    kps = lk.detect(a)
    kps = kps[inside(kps, shift)]
    res = lk.track(a, b, kps)
    err = np.linalg.norm(res.kps - (kps + shift), axis=1)
    assert res.valid.mean() > 0.8 and np.mean(err[res.valid] <= 0.5) > 0.9


def test_learned_bf16_convolutions_stay_close_to_float32():
    # the bfloat16 inference path (on where the CPU has AMX) against float32 on the same image:
    # unit descriptors within 5e-4 (cosine), scores within 1e-2 of their spread (measured 3e-3)
    import torch

    from momentba_plugin.frontend import load_network
    from momentba_plugin.frontend.network import bf16_is_fast

    assert isinstance(bf16_is_fast(), bool)
    net = load_network()[0].to(memory_format=torch.channels_last)
    img = cv2.GaussianBlur(np.random.default_rng(5).random((96, 128)).astype(np.float32), (0, 0), 1.0)
    s32, d32 = net.infer(img)
    s16, d16 = net.infer(img, bf16=True)
    cosine = np.einsum("ij,ij->i", d32, d16)
    assert cosine.min() > 0.9995 and np.median(cosine) > 0.99995  # measured 0.99998, 0.999995
    assert np.abs(s16 - s32).max() < 1e-2 * (s32.max() - s32.min())
