"""Real-frame training pairs (exact homography truth, seeded augmentation, the validation split), the
calibrating moment NLL (tau_cov moves towards the known spread) and starting from trained weights."""
import cv2
import numpy as np
import pytest
import torch

from momentba_plugin.errors import ConfigError
from momentba_plugin.train.descriptors import TrainConfig, Trainee, batch_loss, make_batch, moment_nll, pair_source
from momentba_plugin.train.handheld import GUARD_FRAMES, RealFrames, real_pair, split_frames
from momentba_plugin.train.pairs import apply_homography, homography_views, motion_blur
from conftest import procedural_frames

TINY_NET = {"c1": 4, "c2": 8, "c4": 8, "desc_dim": 8}


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def frame_folder(tmp_path_factory):
    """Twelve frames of the handheld clip's size (360x640) of procedural texture."""
    return procedural_frames(tmp_path_factory.mktemp("frames"), 12, (360, 640))


def test_homography_views_map_every_source_coordinate_exactly():
    """Source = the ramps (x, y) of its own pixel coordinates (bilinear warping reproduces a linear
    function exactly), so both views show at each pixel where in the source it comes from: at random
    sub-pixel points p_A and p_B = H_ab p_A they must show the same source position."""
    sh, sw = 256, 320
    ys, xs = np.mgrid[0:sh, 0:sw].astype(np.float32)
    source = np.dstack([xs, ys])
    for seed in range(5):
        rng = np.random.default_rng(seed)
        image_a, image_b, H_ab = homography_views(rng, source, (128, 192))
        pa = rng.uniform([10, 10], [181, 117], (200, 2))
        pb = apply_homography(H_ab, pa)
        inside = ((pb >= 1) & (pb <= [190, 126])).all(1)
        assert inside.sum() > 50
        sa, sb = _bilinear(image_a, pa[inside]), _bilinear(image_b, pb[inside])
        # source px; float32 ramps up to 320 and OpenCV's fixed-point bilinear weights (1/32 px) bound it
        assert np.abs(sa - sb).max() < 0.05
        assert np.abs(sa - sb).max() < 0.01 * np.abs(pa[inside] - pb[inside]).max()  # not a near-identity


def _bilinear(img, pts):
    """img (H, W, C) sampled bilinearly (float64) at points (N, 2) (u, v) px inside it."""
    x0, y0 = np.floor(pts[:, 0]).astype(int), np.floor(pts[:, 1]).astype(int)
    fx, fy = (pts[:, 0] - x0)[:, None], (pts[:, 1] - y0)[:, None]
    im = img.astype(np.float64)
    return ((1 - fx) * (1 - fy) * im[y0, x0] + fx * (1 - fy) * im[y0, x0 + 1]
            + (1 - fx) * fy * im[y0 + 1, x0] + fx * fy * im[y0 + 1, x0 + 1])


def test_real_pair_truth_is_its_homography_and_the_content_agrees(frame_folder):
    frames = RealFrames(frame_folder)
    rng = np.random.default_rng(4)
    pair = real_pair(rng, frames, frames.train, (128, 192), 64, blur_prob=0.0)
    np.testing.assert_allclose(pair.points_b, apply_homography(pair.H_ab, pair.points_a), atol=1e-9)
    inside = ((pair.points_b > 8) & (pair.points_b < [183, 119])).all(1)

    def patches(img, pts):
        return np.stack([cv2.getRectSubPix(img, (9, 9), (float(x), float(y))).ravel() for x, y in pts])

    def ncc(x, y):
        x, y = x - x.mean(1, keepdims=True), y - y.mean(1, keepdims=True)
        return (x * y).sum(1) / np.sqrt((x * x).sum(1) * (y * y).sum(1) + 1e-12)

    A, B = patches(pair.image_a, pair.points_a[inside]), patches(pair.image_b, pair.points_b[inside])
    textured = A.std(1) > 0.02
    assert textured.sum() > 15
    assert np.median(ncc(A, B)[textured]) > 0.8 > 0.4 > np.median(ncc(A, np.roll(B, 5, 0))[textured])


def test_real_pairs_and_their_augmentations_are_seeded(frame_folder):
    frames = RealFrames(frame_folder)
    draw = lambda seed, prob: real_pair(np.random.default_rng(seed), frames, frames.train, (96, 128), 16,
                                        blur_prob=prob)
    p, q = draw(7, 1.0), draw(7, 1.0)
    np.testing.assert_array_equal(p.image_a, q.image_a)
    np.testing.assert_array_equal(p.image_b, q.image_b)
    np.testing.assert_array_equal(p.points_b, q.points_b)
    assert not np.array_equal(p.image_b, draw(8, 1.0).image_b)


def test_motion_blur_spreads_along_its_direction_and_keeps_the_centroid():
    img = np.zeros((41, 41), np.float32)
    img[20, 20] = 1.0
    ys, xs = np.mgrid[0:41, 0:41]
    spreads = []
    for seed in range(20):
        out = motion_blur(np.random.default_rng(seed), img, 9.0)
        assert out.sum() == pytest.approx(1.0, abs=1e-5)
        assert (out * xs).sum() == pytest.approx(20.0, abs=1e-3) and (out * ys).sum() == pytest.approx(20.0, abs=1e-3)
        d = np.c_[xs.ravel(), ys.ravel()] - 20.0
        cov = (d * out.ravel()[:, None]).T @ d / out.sum()
        spreads.append(np.sqrt(np.linalg.eigvalsh(cov)))
    spreads = np.array(spreads)
    assert spreads[:, 1].max() > 1.5  # some blurs are long
    assert np.all(spreads[:, 0] < 0.6)  # and every one is a line, not a disc


def test_validation_split_is_a_disjoint_block_after_a_guard():
    train, val = split_frames(472)
    assert (train[0], train[-1], val[0], val[-1]) == (0, 383, 392, 471)
    for n in (12, 50, 472, 1000):
        train, val = split_frames(n)
        assert not set(train) & set(val)
        assert val[0] - train[-1] == GUARD_FRAMES + 1 and val[-1] == n - 1 and train[0] == 0
        assert np.all(np.diff(val) == 1) and np.all(np.diff(train) == 1)
    with pytest.raises(ConfigError, match="too few"):
        split_frames(5)


def test_training_draws_real_pairs_from_the_training_block_only(frame_folder, monkeypatch):
    used = []
    real_frame = RealFrames.frame
    monkeypatch.setattr(RealFrames, "frame", lambda self, i: used.append(int(i)) or real_frame(self, i))
    cfg = TrainConfig.from_dict(dict(steps=2, batch=3, points=16, crop=(64, 96), render_fraction=0.0,
                                     pair_fraction=0.0, real_images=str(frame_folder), real_fraction=1.0,
                                     network=TINY_NET))
    draw = pair_source(cfg)
    for step in range(4):
        pairs, _ = make_batch(cfg, step, draw)
        assert all(p.H_ab is not None for p in pairs)
    train, _ = split_frames(12)
    assert used and set(used) <= set(train)


def test_real_image_options_are_checked(tmp_path):
    with pytest.raises(ConfigError, match="needs real_images"):
        TrainConfig.from_dict({"real_fraction": 0.5})
    with pytest.raises(ConfigError, match="real_fraction"):
        TrainConfig.from_dict({"real_fraction": 1.5, "real_images": str(tmp_path)})
    with pytest.raises(ConfigError, match="tau_from"):
        TrainConfig.from_dict({"tau_from": "guess"})
    with pytest.raises(ConfigError, match="does not exist"):
        RealFrames(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match="no \\*.png"):
        RealFrames(tmp_path)


def _gaussian_maps(n, curvature_var, seed, spread):
    """Response maps C = -|x - c|^2 / (2 v) (v = curvature_var, response units x px^2) peaked at the map
    centre c, and true positions c + e with e ~ N(0, spread^2 I) (px)."""
    size, c = 31, 15.0
    ys, xs = np.mgrid[0:size, 0:size]
    C = -((xs - c) ** 2 + (ys - c) ** 2) / (2.0 * curvature_var)
    resp = torch.from_numpy(np.broadcast_to(C, (n, size, size)).copy())
    e = np.random.default_rng(seed).normal(0.0, spread, (n, 2))
    return resp, torch.ones(resp.shape, dtype=torch.bool), c + e, e


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nll_moves_tau_to_the_known_spread(seed):
    """softmax(C / tau) of the maps above times the sigma_w window is Gaussian with variance
    s(tau) = (1 / (v tau) + 1 / sigma_w^2)^-1 per axis, and the likelihood of the truths is largest at
    s = mean |e|^2 / 2 (the sample's spread), i.e. at tau* = 1 / (v (1 / s* - 1 / sigma_w^2)): the
    NLL's gradient in log tau must push tau up below tau* and down above it, 2 % away included; an
    Adam step on log tau from either side moves it towards tau*."""
    v, sigma_w, spread = 4.0, 15.0, 1.5
    resp, valid, truth, e = _gaussian_maps(200, v, seed, spread)
    inlier = np.ones(len(e), bool)
    s_star = np.mean((e ** 2).sum(1)) / 2.0
    tau_star = 1.0 / (v * (1.0 / s_star - 1.0 / sigma_w ** 2))
    settings = dict(sigma_w=sigma_w, eig_min=0.25, eig_max=100.0)

    def nll(log_tau):
        return moment_nll(resp / log_tau.exp(), valid, truth, inlier, **settings)

    def grad_at(tau):
        log_tau = torch.tensor(float(np.log(tau)), dtype=torch.float64, requires_grad=True)
        nll(log_tau).backward()
        return float(log_tau.grad)

    assert grad_at(0.3 * tau_star) < grad_at(0.98 * tau_star) < 0 < grad_at(1.02 * tau_star) < grad_at(3.0 * tau_star)
    for start in (0.3 * tau_star, 3.0 * tau_star):
        log_tau = torch.nn.Parameter(torch.tensor(float(np.log(start)), dtype=torch.float64))
        opt = torch.optim.Adam([log_tau], lr=0.1)
        opt.zero_grad()
        nll(log_tau).backward()
        opt.step()
        assert abs(float(log_tau.detach()) - np.log(tau_star)) < abs(np.log(start / tau_star)) - 0.05


def test_covariance_parameters_are_learned_where_configured():
    """tau_cov always, sigma_w and eig_min when asked: each gets a gradient from the batch loss."""
    torch.manual_seed(0)
    cfg = TrainConfig.from_dict(dict(steps=2, batch=2, points=32, crop=(64, 96), render_fraction=0.0,
                                     pair_fraction=0.0, nll_weight=1.0, learn_sigma_w=True, learn_eig_min=True,
                                     eig_min=80.0, network=TINY_NET))  # untrained: Sigma ~ 57-100 px^2, some meet it
    model = Trainee(cfg)
    pairs, offsets = make_batch(cfg, 0, pair_source(cfg))
    loss, stats = batch_loss(model, cfg, pairs, offsets)
    loss.backward()
    assert stats["tau_cov"] == pytest.approx(cfg.tau_cov_init)
    for p in (model.log_tau_cov, model.log_sigma_w, model.log_eig_min):
        assert p.grad is not None and torch.isfinite(p.grad) and p.grad.abs() > 0
    fixed = Trainee(TrainConfig.from_dict(dict(network=TINY_NET)))
    assert not fixed.log_sigma_w.requires_grad and not fixed.log_eig_min.requires_grad


def test_training_starts_from_trained_weights():
    from momentba_plugin.frontend.learned import load_network
    net, meta = load_network()
    model = Trainee(TrainConfig.from_dict({"init_weights": str(_shipped()), "network": meta["network"],
                                           "tau_cov_init": None}))
    for (k, v), (_, w) in zip(net.state_dict().items(), model.net.state_dict().items()):
        torch.testing.assert_close(v, w, msg=k)
    assert model.covariance_settings()["tau"] == pytest.approx(meta["tau"], rel=1e-6)
    with pytest.raises(ConfigError, match="is not the configured"):
        Trainee(TrainConfig.from_dict({"init_weights": str(_shipped()), "network": TINY_NET}))


def _shipped():
    from importlib import resources
    return resources.files("momentba_plugin.weights")
