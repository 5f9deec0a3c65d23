"""Descriptor training: exact pair geometry (homography and render pairs), the moment NLL term,
reproducibility from a seed, resume, the CLI short mode."""
import cv2
import numpy as np
import pytest
import torch

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.image import to_grey_float32
from momentba_plugin.train.descriptors import TrainConfig, bilinear_target, make_batch, pair_source, train
from momentba_plugin.train.pairs import homography_pair, random_homography, apply_homography
from momentba_plugin.train.procedural import procedural_image

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


TINY = dict(steps=4, batch=2, points=16, crop=(64, 96), render_fraction=0.0, pair_fraction=0.0,
            checkpoint_every=2, log_every=2,
            network={"c1": 4, "c2": 8, "c4": 8, "desc_dim": 8})


def test_homography_pair_points_show_the_same_content():
    """Patches at points_a in A and at points_b in B agree (NCC), far better than at shuffled points."""
    rng = np.random.default_rng(0)
    pair = homography_pair(rng, procedural_image(rng, 224, 288), (160, 224), 64, border=12)
    inside = ((pair.points_b > 12) & (pair.points_b < [211, 147])).all(1)
    pa, pb = pair.points_a[inside], pair.points_b[inside]

    def patches(img, pts):
        return np.stack([cv2.getRectSubPix(img, (9, 9), (float(x), float(y))).ravel() for x, y in pts])

    A, B = patches(pair.image_a, pa), patches(pair.image_b, pb)

    def ncc(x, y):
        x = x - x.mean(1, keepdims=True)
        y = y - y.mean(1, keepdims=True)
        return (x * y).sum(1) / np.sqrt((x * x).sum(1) * (y * y).sum(1) + 1e-12)

    textured = A.std(1) > 0.02
    assert textured.sum() > 10
    right = np.median(ncc(A, B)[textured])
    wrong = np.median(ncc(A, np.roll(B, 7, axis=0))[textured])
    assert right > 0.8 and wrong < 0.4


def _patch_ncc(img_a, pts_a, img_b, pts_b, size=9):

    def patches(img, pts):
        return np.stack([cv2.getRectSubPix(img, (size, size), (float(x), float(y))).ravel() for x, y in pts])

    A, B = patches(img_a, pts_a), patches(img_b, pts_b)
    A = A - A.mean(1, keepdims=True)
    B = B - B.mean(1, keepdims=True)
    return (A * B).sum(1) / np.sqrt((A * A).sum(1) * (B * B).sum(1) + 1e-12), A.std(1)


@pytest.fixture(scope="module")
def small_render():
    """Frames 0 and 3 of a small synthetic sequence with aggressive motion (real parallax)."""
    from momentba_plugin.synth import render_sequence
    from momentba_plugin.train.pairs import View
    seq = render_sequence("boxes", 4, seed=5, motion="aggressive", width=256, height=192)
    views = []
    for k in (0, 3):
        f = seq.render(k)
        views.append(View(to_grey_float32(f.image), f.depth, seq.T_wc[k]))
    return views, seq.camera


def test_render_pair_points_show_the_same_content_under_real_motion(small_render):
    """Render pair: patches at points_a in crop A and at points_b in crop B agree (NCC) far better
    than shuffled ones, the motion between them is not a pure shift (parallax), and points with no
    visible match are NaN, never a guess."""
    from momentba_plugin.train.pairs import render_pair
    (a, b), camera = small_render
    rng = np.random.default_rng(3)
    pair = render_pair(rng, a, b, camera, (128, 192), 96, border=8)
    assert pair.image_a.shape == pair.image_b.shape == (128, 192) and pair.image_a.dtype == np.float32
    seen = np.isfinite(pair.points_b).all(1)
    inside = seen & ((pair.points_b > 8) & (pair.points_b < [183, 119])).all(1)
    assert inside.sum() > 40
    right, std = _patch_ncc(pair.image_a, pair.points_a[inside], pair.image_b, pair.points_b[inside])
    wrong, _ = _patch_ncc(pair.image_a, pair.points_a[inside], pair.image_b, np.roll(pair.points_b[inside], 5, 0))
    textured = std > 0.02
    assert textured.sum() > 20
    assert np.median(right[textured]) > 0.5 and np.median(wrong[textured]) < 0.3
    # the truth is where the content is: 1.5 px off in any direction matches worse (the photometric
    # jitter and the renderer's noise lower every NCC alike)
    for step in ([1.5, 0], [-1.5, 0], [0, 1.5], [0, -1.5]):
        off, _ = _patch_ncc(pair.image_a, pair.points_a[inside], pair.image_b, pair.points_b[inside] + step)
        assert np.median(right[textured]) > np.median(off[textured]) + 0.05
    flow = pair.points_b[seen] - pair.points_a[seen]
    assert np.ptp(flow, axis=0).max() > 1.0  # not one rigid shift: depth-dependent motion


def test_moment_nll_of_a_gaussian_response_is_the_closed_form():
    """Logits = log of a Gaussian N(c, S0) over the window: the moment covariance is the product of
    it with the sigma_w window, (S0^-1 + I / sigma_w^2)^-1, and the NLL of a truth t is
    1/2 (t - c)^T Sigma^-1 (t - c) + 1/2 log det Sigma; the same with sigma_w and eig_min given as
    (learnable) tensors."""
    from momentba_plugin.train.descriptors import moment_nll
    cfg = TrainConfig()
    S0 = np.array([[4.0, 1.5], [1.5, 2.0]])
    size, c = 41, np.array([20.0, 20.0])
    ys, xs = np.mgrid[0:size, 0:size]
    d = np.stack([xs - c[0], ys - c[1]], -1)
    logits = -0.5 * np.einsum("hwi,ij,hwj->hw", d, np.linalg.inv(S0), d)
    z = torch.from_numpy(np.stack([logits, logits]))
    valid = torch.ones(z.shape, dtype=torch.bool)
    truth = np.array([[21.0, 18.5], [17.0, 23.0]])
    settings = dict(sigma_w=cfg.sigma_w, eig_min=cfg.eig_min, eig_max=cfg.eig_max)
    got = moment_nll(z, valid, truth, np.array([True, True]), **settings).item()
    Sigma = np.linalg.inv(np.linalg.inv(S0) + np.eye(2) / cfg.sigma_w ** 2)
    e = truth - c
    want = 0.5 * (np.mean(np.einsum("ni,ij,nj->n", e, np.linalg.inv(Sigma), e)) + np.log(np.linalg.det(Sigma)))
    assert got == pytest.approx(want, rel=1e-3)
    only_first = moment_nll(z, valid, truth, np.array([True, False]), **settings).item()
    assert only_first == pytest.approx(0.5 * (e[0] @ np.linalg.inv(Sigma) @ e[0] + np.log(np.linalg.det(Sigma))),
                                       rel=1e-3)
    as_tensors = moment_nll(z, valid, truth, np.array([True, True]), sigma_w=torch.tensor(cfg.sigma_w),
                            eig_min=torch.tensor(cfg.eig_min), eig_max=cfg.eig_max).item()
    assert as_tensors == pytest.approx(want, rel=1e-3)


def test_moment_nll_gradient_reaches_the_network_and_tau_and_training_lowers_it():
    from momentba_plugin.train.descriptors import Trainee, batch_loss
    torch.manual_seed(0)
    cfg = TrainConfig.from_dict({**TINY, "batch": 2, "points": 32, "nll_weight": 1.0})
    model = Trainee(cfg)
    pairs, offsets = make_batch(cfg, 0, pair_source(cfg))
    loss, stats = batch_loss(model, cfg, pairs, offsets)
    assert stats["nll"] != 0.0 and np.isfinite(stats["nll"])
    loss.backward()
    assert model.log_tau.grad is not None and model.log_tau.grad.abs() > 0
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.net.parameters())
    assert model.net.desc_head.weight.grad.abs().sum() > 0
    # only the NLL term: it goes down on a fixed batch
    cfg_nll = TrainConfig.from_dict({**TINY, "batch": 2, "points": 32, "nll_weight": 1.0})
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    first = None
    for _ in range(30):
        loss, stats = batch_loss(model, cfg_nll, pairs, offsets)
        nll_only = loss - stats["ce"] - cfg_nll.score_weight * stats["bce"]
        first = stats["nll"] if first is None else first
        opt.zero_grad()
        nll_only.backward()
        opt.step()
    assert stats["nll"] < first - 0.5


def test_render_pairs_in_batches_are_reproducible(tmp_path, monkeypatch):
    """With pair_fraction 1 every pair is a render pair, drawn from (seed, step) only."""
    from momentba_plugin.train import descriptors as d
    from momentba_plugin.synth import render_sequence as real_render

    monkeypatch.setattr("momentba_plugin.synth.scene_names", lambda: ["boxes"])
    monkeypatch.setattr("momentba_plugin.synth.render_sequence",
                        lambda name, frames, seed, motion=None: real_render(name, frames, seed=seed, motion=motion,
                                                                           width=256, height=192))
    cfg = TrainConfig.from_dict({**TINY, "pair_fraction": 1.0, "render_frames": 4})
    draw = d.pair_source(cfg, tmp_path)
    assert (tmp_path / "render_pool.npz").exists()
    again = d.pair_source(cfg, tmp_path)  # from the cache
    (p1, _), (p2, _) = d.make_batch(cfg, 5, draw), d.make_batch(cfg, 5, again)
    np.testing.assert_array_equal(p1[1].image_b, p2[1].image_b)
    np.testing.assert_array_equal(p1[1].points_b, p2[1].points_b)
    assert not np.array_equal(p1[0].image_a, d.make_batch(cfg, 6, draw)[0][0].image_a)


def test_random_homography_maps_corners_consistently_with_cv2():
    H = random_homography(np.random.default_rng(1), 100, 150)
    pts = np.array([[0.0, 0.0], [149.0, 0.0], [30.5, 70.25]])
    np.testing.assert_allclose(apply_homography(H, pts), cv2.perspectiveTransform(pts[None], H)[0], atol=1e-9)


def testbilinear_target_is_a_distribution_centred_on_the_truth():
    t = np.array([[3.25, 4.5], [0.0, 0.0], [9.9, 1.1]])
    tg = bilinear_target(t, 11)
    np.testing.assert_allclose(tg.sum((1, 2)), 1.0, atol=1e-6)
    ys, xs = np.mgrid[0:11, 0:11]
    np.testing.assert_allclose(np.c_[(tg * xs).sum((1, 2)), (tg * ys).sum((1, 2))], t, atol=1e-5)


def test_batches_depend_only_on_seed_and_step():
    cfg = TrainConfig.from_dict(dict(TINY))
    draw = pair_source(cfg)
    (p1, o1), (p2, o2) = make_batch(cfg, 3, draw), make_batch(cfg, 3, draw)
    np.testing.assert_array_equal(p1[0].image_b, p2[0].image_b)
    np.testing.assert_array_equal(o1, o2)
    p3, _ = make_batch(cfg, 4, draw)
    assert not np.array_equal(p1[0].image_a, p3[0].image_a)


def test_training_is_reproducible_and_resume_matches_an_uninterrupted_run(tmp_path):
    cfg = TrainConfig.from_dict(dict(TINY))
    straight = train(cfg, tmp_path / "a", progress=False)
    again = train(cfg, tmp_path / "b", progress=False)
    half = TrainConfig.from_dict({**TINY, "steps": 4})
    # interrupt after the step-2 checkpoint by training a copy whose loop we stop early
    from momentba_plugin.train import descriptors as d
    calls = {"n": 0}
    real = d.batch_loss

    def stop_after_two(*a, **k):
        calls["n"] += 1
        if calls["n"] > 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    d.batch_loss = stop_after_two
    try:
        with pytest.raises(KeyboardInterrupt):
            train(half, tmp_path / "c", progress=False)
    finally:
        d.batch_loss = real
    resumed = train(half, tmp_path / "c", resume=True, progress=False)
    for (k, v), (_, w), (_, r) in zip(straight.state_dict().items(), again.state_dict().items(),
                                      resumed.state_dict().items()):
        torch.testing.assert_close(v, w, msg=f"seeded runs differ in {k}")
        torch.testing.assert_close(v, r, msg=f"resumed run differs in {k}")
    assert (tmp_path / "a" / "descriptor_net.pt").exists() and (tmp_path / "a" / "training_log.txt").exists()


def test_resume_with_another_config_and_unknown_keys_are_errors(tmp_path):
    train(TrainConfig.from_dict(dict(TINY)), tmp_path, progress=False)
    with pytest.raises(ConfigError, match="different config"):
        train(TrainConfig.from_dict({**TINY, "lr": 1e-4}), tmp_path, resume=True, progress=False)
    with pytest.raises(ConfigError, match="unknown keys"):
        TrainConfig.from_dict({"stepz": 3})


def test_training_lowers_the_loss_on_a_fixed_batch():
    from momentba_plugin.train.descriptors import Trainee, batch_loss
    torch.manual_seed(0)
    cfg = TrainConfig.from_dict({**TINY, "batch": 2, "points": 32})
    model = Trainee(cfg)
    pairs, offsets = make_batch(cfg, 0, pair_source(cfg))
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    first = None
    for _ in range(40):
        loss, stats = batch_loss(model, cfg, pairs, offsets)
        first = stats["ce"] if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert stats["ce"] < 0.7 * first


@pytest.mark.slow
def test_cli_short_mode_reproduces_a_working_model(tmp_path):
    """`momentba train descriptors --short` from scratch: weights + config + log, a calibrated tau,
    and a network that tracks a known shift better than chance."""
    from momentba_plugin.cli import main
    from momentba_plugin.frontend import SimilarityTracker
    import yaml
    assert main(["train", "descriptors", "--out", str(tmp_path), "--short", "--quiet"]) == 0
    meta = yaml.safe_load((tmp_path / "descriptor_net.yaml").read_text())
    assert 0.002 <= meta["tau"] <= 0.5 and "calibration" in meta
    assert cv2.imread(str(tmp_path / "training_curve.png")) is not None
    rng = np.random.default_rng(2)
    big = procedural_image(rng, 300, 380)
    a, b = big[20:260, 20:340], big[25:265, 28:348]  # B(x) = A(x + (8, 5))  ->  match = x - (8, 5)
    t = SimilarityTracker("learned", weights=str(tmp_path), min_score=0.0, fb_threshold=0)
    kps = t.detect(to_grey_float32(a))
    kps = kps[(kps[:, 0] > 20) & (kps[:, 1] > 20)]
    res = t.track(a, b, kps)
    err = np.linalg.norm(res.kps - (kps - [8, 5]), axis=1)
    assert np.mean(err <= 3.0) > 0.5
