"""The compiled correlation kernel (frontend/_fastcorr.c via fastcorr.py) against the numpy / torch code.

Each case computes the same maps twice: with the kernel off (the reference: `fastcorr.available`
patched to False) and with it on (MOMENTBA_NO_FASTPATH removed for the call; the instance
MOMENTBA_FASTPATH_ISA names, else the widest the CPU runs). Tolerances from the measured spread
(3 seeds x 4 radii, 640x480 noise texture, 1000 points): NCC max |diff| 1.1e-5 (float32 sums in
another order, magnified by 1 / patch norm on low-contrast windows), descriptor maps 1.8e-7; the
tracker's matches 7.6e-6 px, covariances 5.9e-4 px^2, the same valid tracks.
"""
import numpy as np
import pytest
import torch

from momentba_plugin.covariance import fastpath
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend import fastcorr, make_frontend
from momentba_plugin.frontend.learned import LearnedSimilarity
from momentba_plugin.frontend.ncc_response import NccImage, ncc_maps

pytestmark = [pytest.mark.skipif(fastcorr._library() is None, reason="compiled correlation kernel not built "
                                 "(pip install -e .)"), pytest.mark.numerics]

NCC_TOL = 1e-4  # 9x the largest measured difference
DESC_TOL = 2e-6


def _images(seed, h=120, w=160):
    import cv2
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.standard_normal((h + 8, w + 8)).astype(np.float32), (0, 0), 1.5)
    big = np.clip(0.5 + big * (0.15 / big.std()), 0, 1).astype(np.float32)
    low = big[4:4 + h, 2:2 + w] * 0.02 + 0.4  # a low-contrast copy: the hard case for float32 NCC sums
    return big[:h, :w].copy(), big[3:3 + h, 1:1 + w].copy(), low.astype(np.float32)


def _points(seed, h=120, w=160, n=150):
    rng = np.random.default_rng(100 + seed)
    pts = rng.uniform([2, 2], [w - 3, h - 3], (n, 2))
    edge = np.array([[0.0, 0.0], [w - 1.0, h - 1.0], [3.5, 60.2], [w - 4.2, 5.0], [-7.0, 30.0], [w + 9.5, h + 2.0]])
    pts = np.concatenate([pts, edge])
    return pts, pts + rng.normal(0, 3, pts.shape)


@pytest.fixture
def kernel(monkeypatch):
    """run(f) -> (f() with the kernel off, f() with it on)."""
    monkeypatch.delenv(fastpath.ENV_DISABLE, raising=False)
    if fastcorr.instance() is None:
        pytest.skip("no kernel instance runs here")
    real = fastcorr.available

    def run(f):
        monkeypatch.setattr(fastcorr, "available", lambda *a, **k: False)
        ref = f()
        monkeypatch.setattr(fastcorr, "available", real)
        calls = []
        monkeypatch.setattr(fastcorr, "_call", lambda name, *args: calls.append(name) or real_call(name, *args))
        fast = f()
        assert calls, "the kernel did not run"
        return ref, fast

    real_call = fastcorr._call
    return run


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("R", [20, 12, 8, 2])
def test_ncc_maps_match_torch(kernel, seed, R):
    a, b, low = _images(seed)
    pts, ctr = _points(seed)
    for cur in (b, low):
        ref_img, cur_img = NccImage(a, 4, precompute=True), NccImage(cur, 4, precompute=True)
        (r0, v0), (r1, v1) = kernel(lambda: ncc_maps(ref_img, cur_img, pts, ctr, R))
        assert r1.dtype == torch.float32 and v1.dtype == torch.bool and r1.shape == r0.shape
        assert torch.equal(v0, v1)
        assert float((r0 - r1).abs().max()) < NCC_TOL
        assert float(r1.abs().max()) <= 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_descriptor_maps_match_numpy(kernel, seed):
    a, b, _ = _images(seed)
    pts, ctr = _points(seed)
    sim = LearnedSimilarity()
    A, B = sim.prepare(a, 2), sim.prepare(b, 2)
    for level, R in ((0, 20), (1, 12), (0, 8)):
        s = 2.0 ** level
        (r0, v0), (r1, v1) = kernel(lambda: sim.responses(A, B, level, pts / s, ctr / s, R))
        assert torch.equal(v0, v1)
        assert float((r0 - r1).abs().max()) < DESC_TOL


@pytest.mark.parametrize("kind", ["ncc", "learned"])
def test_tracker_outputs_match(kernel, kind):
    a, b, _ = _images(3, 240, 320)
    tracker = make_frontend(kind, 300)
    kps = tracker.detect(a)
    res0, res1 = kernel(lambda: make_frontend(kind, 300).track(a, b, kps, predicted=kps + [1.0, 2.0]))
    assert np.array_equal(res0.valid, res1.valid) and res0.valid.sum() > 50
    v = res0.valid
    assert np.abs(res0.kps[v] - res1.kps[v]).max() < 1e-4
    assert np.abs(res0.cov[v] - res1.cov[v]).max() < 1e-2


def test_follows_the_fastpath_variables(monkeypatch):
    monkeypatch.setenv(fastpath.ENV_DISABLE, "1")
    assert fastcorr.instance() is None and not fastcorr.available(20, 4)
    monkeypatch.delenv(fastpath.ENV_DISABLE)
    monkeypatch.setenv(fastpath.ENV_ISA, "mmx")
    with pytest.raises(ConfigError, match=fastpath.ENV_ISA):
        fastcorr.instance()
    for name in fastpath.supported_instances():
        monkeypatch.setenv(fastpath.ENV_ISA, name)
        assert fastcorr.instance() == name
    monkeypatch.delenv(fastpath.ENV_ISA)
    assert not fastcorr.available(fastcorr._state["max_radius"] + 1)


@pytest.mark.parametrize("seed", [0, 1])
def test_ambiguous_on_chosen_rows_matches_numpy(kernel, seed):
    """The ratio test on real descriptor maps (many near-ties), chosen rows, tiny to large margins."""
    from momentba_plugin.frontend.ambiguity import ambiguous
    a, b, _ = _images(seed)
    pts, ctr = _points(seed)
    sim = LearnedSimilarity()
    resp, valid = sim.responses(sim.prepare(a, 1), sim.prepare(b, 1), 0, pts, ctr, 12)
    rows = np.flatnonzero(np.random.default_rng(seed).random(len(pts)) > 0.3)
    for margin in (1e-4, 4e-3, 0.05, 0.3):
        got0, got1 = kernel(lambda: ambiguous(resp, valid, margin, rows=rows))
        assert len(got1) == len(rows) and 0 < got0.sum() < len(rows) or margin == 1e-4
        np.testing.assert_array_equal(got0, got1)


@pytest.mark.parametrize("threads", [2, 3])
def test_maps_on_several_threads_are_bit_identical_to_one(monkeypatch, threads):
    monkeypatch.delenv(fastpath.ENV_DISABLE, raising=False)
    if fastcorr.instance() is None:
        pytest.skip("no kernel instance runs here")
    a, b, _ = _images(4)
    pts, ctr = _points(4)
    ref_img, cur_img = NccImage(a, 4, precompute=True), NccImage(b, 4, precompute=True)
    sim = LearnedSimilarity()
    A, B = sim.prepare(a, 1), sim.prepare(b, 1)
    both = lambda: (ncc_maps(ref_img, cur_img, pts, ctr, 12), sim.responses(A, B, 0, pts, ctr, 20))
    bands = []
    real_call = fastcorr._call
    count_at = {"mc_ncc_maps": 7, "mc_descriptor_maps": 4}  # where each kernel takes its map count
    monkeypatch.setattr(fastcorr, "_call", lambda name, *args: bands.append(args[count_at[name]])
                        or real_call(name, *args))
    one = both()
    assert bands == [len(pts), len(pts)]
    with fastcorr.kernel_threads(threads):
        several = both()
    assert fastcorr._state["threads"] == 1 and sorted(bands[2:]) == sorted(
        len(x) for x in np.array_split(np.arange(len(pts)), threads)) * 2
    for (r1, v1), (r2, v2) in zip(one, several):
        assert torch.equal(v1, v2) and torch.equal(r1, r2)


def test_tracker_kernel_threads_option(monkeypatch):
    monkeypatch.delenv(fastpath.ENV_DISABLE, raising=False)
    a, b, _ = _images(5, 240, 320)
    one, two = make_frontend("ncc", 300), make_frontend("ncc", 300, kernel_threads=2)
    kps = one.detect(a)
    r1, r2 = one.track(a, b, kps), two.track(a, b, kps)
    assert np.array_equal(r1.valid, r2.valid) and np.array_equal(r1.kps, r2.kps, equal_nan=True)
    assert np.array_equal(r1.cov, r2.cov, equal_nan=True)
    with pytest.raises(ConfigError, match="kernel_threads"):
        make_frontend("ncc", 300, kernel_threads=0)
    with pytest.raises(ConfigError, match="threads"):
        with fastcorr.kernel_threads(0):
            pass
