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
    assert np.mean(err[res.valid] <= 1.0) > 0.9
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


@pytest.mark.parametrize("shape", [(96, 128), (45, 67)])  # even and odd sides (half-resolution rounding)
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
