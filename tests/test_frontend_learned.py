"""The learned tracker with the shipped weights: offline loading, known shifts and a homography."""
import math
from importlib import resources

import cv2
import numpy as np
import pytest
import yaml

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend import SimilarityTracker, load_network

from test_frontend import inside, shifted_pair

pytestmark = pytest.mark.numerics  # float32 convolutions: make test-isa re-runs them on SSE-only code paths


@pytest.fixture(scope="module")
def tracker():
    return SimilarityTracker("learned", num_features=300, threads=1)


def test_shipped_weights_load_offline_and_are_small():
    root = resources.files("momentba_plugin.weights")
    weights = root / "descriptor_net.pt"
    assert weights.is_file() and (root / "training_log.txt").is_file()
    assert len(weights.read_bytes()) < 1_000_000
    meta = yaml.safe_load((root / "descriptor_net.yaml").read_text())
    assert meta["tau"] > 0 and meta["training"]["steps"] > 0
    net, meta2 = load_network()
    assert meta2["tau"] == meta["tau"]
    assert all(p.dtype.is_floating_point and p.dtype.itemsize == 4 for p in net.parameters())


def test_missing_weights_folder_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="weights not found"):
        SimilarityTracker("learned", weights=str(tmp_path))


@pytest.mark.parametrize("shift", [(3, -2), (-37, 41)])
def test_learned_tracks_known_shifts(tracker, shift):
    a, b = shifted_pair(shift)
    kps = tracker.detect(a)
    kps = kps[inside(kps, shift)]
    assert len(kps) > 100
    res = tracker.track(a, b, kps)
    err = np.linalg.norm(res.kps - (kps + shift), axis=1)
    assert res.valid.mean() > 0.6
    # 1.5 px, not 1: the stride-2 descriptor maps put matches of an odd displacement half a pixel off
    # along that axis (median error (-0.5, -0.5) px for (-37, 41), (0.5, 0) for (3, -2); docs/frontend-and-training.md)
    assert np.mean(err[res.valid] <= 1.5) > 0.9
    assert np.isfinite(res.cov).all() and (np.linalg.eigvalsh(res.cov) > 0).all()


def test_learned_tracks_through_a_rotation_and_zoom(tracker):
    a, _ = shifted_pair((0, 0), seed=11)
    h, w = a.shape
    H = cv2.getRotationMatrix2D((w / 2, h / 2), 8.0, 1.08)
    b = cv2.warpAffine(a, H, (w, h), flags=cv2.INTER_LINEAR)
    kps = tracker.detect(a)
    truth = kps @ H[:, :2].T + H[:, 2]
    keep = ((truth > 25) & (truth < [w - 26, h - 26])).all(1)
    res = tracker.track(a, b, kps[keep])
    err = np.linalg.norm(res.kps - truth[keep], axis=1)
    assert res.valid.mean() > 0.5 and np.mean(err[res.valid] <= 2.0) > 0.85


def test_learned_blank_image_and_border_keypoints(tracker):
    blank = np.zeros((100, 140), np.uint8)
    assert tracker.detect(blank).shape == (0, 2)
    res = tracker.track(blank, blank, np.array([[0.0, 0.0], [139.0, 99.0], [70.0, 50.0]]))
    assert not res.valid.any() and np.isfinite(res.cov).all() and np.isfinite(res.kps).all()


# even and odd sides (half-resolution rounding); 150 rows: three strips of INFER_STRIP_ROWS, the last partial
@pytest.mark.parametrize("shape", [(96, 128), (45, 67), (150, 70)])
def test_inference_path_equals_the_training_forward(shape):
    import torch

    from momentba_plugin.frontend.network import channels_last_unit

    net, _ = load_network()
    fast = load_network()[0].to(memory_format=torch.channels_last)
    img = cv2.GaussianBlur(np.random.default_rng(4).random(shape).astype(np.float32), (0, 0), 1.0)
    with torch.inference_mode():
        logits, desc = net(torch.from_numpy(img)[None, None])
    score, rows = fast.infer(img)
    assert score.shape == tuple(desc.shape[-2:]) and rows.shape == (score.size, desc.shape[1])
    np.testing.assert_allclose(score, logits[0, 0].numpy(), atol=1e-5)
    np.testing.assert_allclose(rows, channels_last_unit(desc), atol=1e-5)


def test_separable_network_is_smaller_and_infers_as_its_forward():
    import torch

    from momentba_plugin.frontend.network import DescriptorNet, NetworkConfig, channels_last_unit

    torch.manual_seed(0)
    net = DescriptorNet(NetworkConfig(separable=True)).eval()
    full = DescriptorNet(NetworkConfig()).eval()
    assert sum(p.numel() for p in net.parameters()) < 0.5 * sum(p.numel() for p in full.parameters())
    img = cv2.GaussianBlur(np.random.default_rng(5).random((150, 70)).astype(np.float32), (0, 0), 1.0)
    with torch.inference_mode():
        logits, desc = net(torch.from_numpy(img)[None, None])
    score, rows = net.to(memory_format=torch.channels_last).infer(img)
    np.testing.assert_allclose(score, logits[0, 0].numpy(), atol=1e-5)
    np.testing.assert_allclose(rows, channels_last_unit(desc), atol=1e-5)


def low_texture_image(h=240, w=320, seed=7):
    """Smooth grey with faint blobs: Shi-Tomasi about 1e-5..1e-4 (trackable, below min_texture 1e-4)
    nearly everywhere, so a detector gated at min_texture alone finds almost nothing."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    return (0.5 + 0.3 * (noise - noise.mean())).astype(np.float32)


def test_learned_fills_low_texture_cells_up_to_num_features(tracker):
    from momentba_plugin.frontend.detector import shi_tomasi_score

    img = low_texture_image()
    texture = shi_tomasi_score(img)
    assert np.mean(texture > 1e-4) < 0.01 and np.mean(texture > 1e-5) > 0.2  # the regime described above
    n = tracker.detector_options.num_features
    kps = tracker.detect(img)
    assert len(kps) >= 0.9 * n
    # spread: every cell of a 4x4 grid over the image gets keypoints
    h, w = img.shape
    cells = np.unique((kps[:, 1] // (h / 4)).astype(int) * 4 + (kps[:, 0] // (w / 4)).astype(int))
    assert len(cells) == 16
    # with the fill switched off only the min_texture-gated score head remains (few points)
    gated_only = SimilarityTracker("learned", num_features=n, fill_texture=math.inf).detect(img)
    assert len(gated_only) < 0.5 * n
    # a blank image still gives none, fill or not
    assert tracker.detect(np.full((120, 160), 0.5, np.float32)).shape == (0, 2)


def test_fill_texture_must_be_a_number():
    with pytest.raises(ConfigError, match="fill_texture"):
        SimilarityTracker("learned", fill_texture="3e-5")  # what YAML 1.1 makes of 3e-5


# --- ratio test on the response map (frontend.ambiguity) -----------------------------------------
def _bumps(centres, heights, size=41, sigma=1.5):
    """Maximum of Gaussian bumps on a broad, strictly decreasing base about the first one (no plateau)."""
    ys, xs = np.mgrid[0:size, 0:size]
    (c0x, c0y) = centres[0]
    out = 0.05 * np.exp(-((xs - c0x) ** 2 + (ys - c0y) ** 2) / (2 * 40.0 ** 2))
    for (cx, cy), h in zip(centres, heights):
        out = np.maximum(out, h * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sigma ** 2)))
    return out


def test_second_peak_finds_the_other_bump_and_ignores_the_main_peaks_slope():
    import torch

    from momentba_plugin.frontend.ambiguity import second_peak
    maps = np.stack([_bumps([(20, 20), (30, 8)], [0.9, 0.6]),   # a second bump 15.6 cells away
                     _bumps([(20, 20)], [0.9]),                 # one smooth bump: no second maximum
                     _bumps([(20, 20), (22, 20)], [0.9, 0.8])])  # two within 2.5 cells count as one
    got = second_peak(torch.from_numpy(maps).float()).numpy()
    assert got[0] == pytest.approx(0.6, abs=1e-6)
    assert got[1] == -np.inf and got[2] == -np.inf
    # masked cells are ignored: hiding the second bump leaves none
    valid = torch.ones(maps.shape, dtype=torch.bool)
    valid[0, :, 26:] = False
    assert second_peak(torch.from_numpy(maps).float(), valid).numpy()[0] == -np.inf


def test_second_peak_matches_a_brute_force_search_on_random_maps():
    import torch

    from momentba_plugin.frontend.ambiguity import second_peak
    rng = np.random.default_rng(0)
    maps = rng.random((50, 15, 19)).astype(np.float32)
    maps[3, 4, 5] = np.nan
    valid = rng.random(maps.shape) > 0.2
    got = second_peak(torch.from_numpy(maps), torch.from_numpy(valid)).numpy()
    C = np.where(valid & np.isfinite(maps), maps, -np.inf)
    for i in range(len(C)):
        by, bx = np.unravel_index(np.argmax(C[i]), C[i].shape)
        best = -np.inf
        for y in range(C.shape[1]):
            for x in range(C.shape[2]):
                nb = C[i, max(y - 1, 0):y + 2, max(x - 1, 0):x + 2]
                if np.isfinite(C[i, y, x]) and C[i, y, x] >= nb.max() and (y - by) ** 2 + (x - bx) ** 2 > 2.5 ** 2:
                    best = max(best, C[i, y, x])
        assert got[i] == best


@pytest.mark.parametrize("plateaus", [False, True])
def test_ambiguous_agrees_with_the_second_peak_margin(plateaus):
    """The tracker's fast test `ambiguous` gives `peak - second_peak < margin` exactly, also with
    masked cells, NaN outside the mask and ties (plateaus), for margins from tiny to large."""
    import torch

    from momentba_plugin.frontend.ambiguity import ambiguous, second_peak
    rng = np.random.default_rng(7 + plateaus)
    maps = (rng.random((200, 15, 19)) * rng.uniform(0.3, 0.8, (200, 1, 1))).astype(np.float32)
    if plateaus:
        maps = np.round(maps * 8) / 8
    valid = rng.random(maps.shape) > 0.2
    rows, cols = rng.integers(1, 14, 200), rng.integers(1, 18, 200)
    maps[np.arange(200), rows, cols] = 1.0  # a main peak above the clutter of each map
    valid[np.arange(200), rows, cols] = True
    r2, c2 = (rows + 7) % 13 + 1, (cols + 8) % 16 + 1  # half the maps: a two-cell plateau at 0.9 far away
    for dc in (0, 1):
        maps[np.arange(100), r2[:100], c2[:100] + dc] = 0.9
        valid[np.arange(100), r2[:100], c2[:100] + dc] = True
    maps[~valid & (rng.random(maps.shape) > 0.5)] = np.nan  # NaN only where the mask hides it
    t, v = torch.from_numpy(maps), torch.from_numpy(valid)
    peak = np.where(valid, maps, -np.inf).reshape(len(maps), -1).max(1)
    second = second_peak(t, v).numpy()
    for margin in (1e-3, 0.15, 0.3, 0.6):
        expected = (torch.from_numpy(peak) - torch.from_numpy(second)).numpy() < margin
        assert 0 < expected.sum() < len(maps) or margin == 1e-3  # both answers occur
        np.testing.assert_array_equal(ambiguous(t, v, margin), expected)


#: (scene, seed) of the ratio test's synthetic pairs (frames 0 -> 2, aggressive motion, 320x240): six
#: scenes with repetitive and weak texture, two seeds each
RATIO_TEST_PAIRS = [(scene, seed) for scene in ("hospital", "office", "warehouse", "room", "corridor", "boxes")
                    for seed in (7, 11)]


def test_ratio_test_removes_wrong_tracks_on_synthetic_pairs():
    """Twelve pairs of synthetic scenes with repetitive and weak texture (truth from depth + poses),
    counts pooled over the pairs: the tracks the ratio test (learned default, 1.5) rejects are wrong
    (> 3 px from the truth) far more often than the tracks it keeps, the fraction of valid tracks
    within 3 px rises, and most of the correct tracks are kept.

    Measured on an AVX2 machine: pooled, 19.9 % of the rejected tracks are wrong against 2.5 % of the
    kept ones (ratio 7.95), precision 0.961 -> 0.975 (+0.014), 93 % of the correct tracks kept; the
    counts are identical under ONEDNN_MAX_CPU_ISA=SSE41 or AVX2, ATEN_CPU_CAPABILITY=default,
    MKL_ENABLE_INSTRUCTIONS=SSE4_2 and MOMENTBA_NO_FASTPATH=1. The bounds lie below the 0.5th
    percentile of a bootstrap over the pairs (ratio 3.9, lift +0.005, kept 0.91), a much larger
    perturbation than the instruction set: one pair's lift ranges from -0.001 to +0.074, so no single
    pair is asserted (one pair's +0.02 failed on an AVX2 machine). A ratio test rejecting at random
    would give a ratio near 1 and no lift."""
    from momentba_plugin.geometry.correspondence import true_correspondences
    from momentba_plugin.synth import render_sequence
    on = SimilarityTracker("learned", num_features=600, threads=1)
    off = SimilarityTracker("learned", num_features=600, threads=1, min_peak_ratio=1.0)
    kept = kept_good = valid_off = good_off = rejected = rejected_wrong = 0
    for scene, seed in RATIO_TEST_PAIRS:
        seq = render_sequence(scene, 3, seed=seed, motion="aggressive", width=320, height=240)
        fa, fb = seq.render(0), seq.render(2)
        kps = on.detect(fa.image)
        truth, visible = true_correspondences(kps, fa.depth, seq.T_wc[0], seq.T_wc[2], seq.camera, fb.depth)
        res_on, res_off = on.track(fa.image, fb.image, kps), off.track(fa.image, fb.image, kps)
        assert not (res_on.valid & ~res_off.valid).any()  # the ratio test only removes tracks
        correct_off = np.linalg.norm(res_off.kps - truth, axis=1) <= 3.0
        correct_on = np.linalg.norm(res_on.kps - truth, axis=1) <= 3.0
        dropped = res_off.valid & ~res_on.valid & visible
        kept += int((res_on.valid & visible).sum())
        kept_good += int((res_on.valid & visible & correct_on).sum())
        valid_off += int((res_off.valid & visible).sum())
        good_off += int((res_off.valid & visible & correct_off).sum())
        rejected += int(dropped.sum())
        rejected_wrong += int((dropped & ~correct_off).sum())
    counts = dict(kept=kept, kept_good=kept_good, valid_off=valid_off, good_off=good_off, rejected=rejected,
                  rejected_wrong=rejected_wrong)
    assert rejected >= 100, counts  # measured 356: it rejects something on these pairs
    wrong_rejected, wrong_kept = rejected_wrong / rejected, 1.0 - kept_good / kept
    assert wrong_rejected > 3.0 * wrong_kept, counts
    assert kept_good / kept > good_off / valid_off + 0.003, counts
    assert kept_good >= 0.85 * good_off, counts


def test_shipped_alternative_weights_load_by_name_and_a_wrong_name_is_a_clear_error():
    net, meta = load_network("separable")
    assert meta["network"]["separable"] and net.config.separable
    net, meta = load_network("handheld")
    assert not net.config.separable and meta["training"]["real_fraction"] > 0
    tracker = SimilarityTracker("learned", 50, weights="separable")
    img = cv2.GaussianBlur(np.random.default_rng(6).random((96, 128)).astype(np.float32), (0, 0), 1.5)
    assert len(tracker.detect(img)) > 0
    with pytest.raises(ConfigError, match="separabel"):
        load_network("separabel")
