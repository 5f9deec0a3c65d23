"""Fine-tuning the learned tracker through the BA (momentba_plugin.train.pose_tuning).

Ground truth: synthetic renders (depth + poses). The checks: the pose loss reaches the network's
parameters through ba_layer (finite, non-zero), a few optimiser steps on one window lower that
window's pose error (fails if the gradient through the BA had the wrong sign or were noise), the
held-out change and its interval follow the paired errors.
"""
import warnings

import numpy as np
import pytest
import torch

from momentba_plugin import synth
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.learned import load_network
from momentba_plugin.train.pose_tuning import PoseTuningConfig, held_out_change, make_window, pose_errors, window_loss


@pytest.fixture(scope="module")
def window():
    """Frames 0, 3, 6, 9, 12 of a small room render: two fixed views and three free ones."""
    seq = synth.render_sequence("room", 13, seed=3, width=320, height=240)
    idx = [0, 3, 6, 9, 12]
    win = make_window([seq.render(i) for i in idx], seq.T_wc[idx], seq.camera, 120, "room:3")
    assert win is not None and len(win.kps) >= 40
    assert win.truth.shape == (4, len(win.kps), 2) and win.visible.shape == (4, len(win.kps))
    return win


def _network():
    net, meta = load_network()
    return net.train(), float(meta["tau"])


@pytest.mark.numerics
def test_pose_loss_reaches_the_network_through_the_ba(window):
    net, tau = _network()
    cfg = PoseTuningConfig(ce_weight=0.0, points=120)
    loss, stats, report = window_loss(net, window, cfg, tau, np.random.default_rng(0))
    loss.backward()
    assert report.backward_ok is not False, report.messages
    grads = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
    assert torch.isfinite(grads).all()
    assert grads.abs().sum() > 0
    assert 0 < stats["pose_deg"] < 5.0  # BA from near the truth with mostly correct tracks


@pytest.mark.numerics
def test_optimising_the_pose_loss_lowers_it(window):
    net, tau = _network()
    cfg = PoseTuningConfig(ce_weight=0.0, points=120, max_offset=0.0)
    before = pose_errors(net, [window], cfg, tau, seed=5)["pose_deg"]
    opt = torch.optim.Adam(net.parameters(), lr=3e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for step in range(12):
            loss, _, _ = window_loss(net, window, cfg, tau, np.random.default_rng([5, 0]))
            opt.zero_grad()
            loss.backward()
            opt.step()
    after = pose_errors(net, [window], cfg, tau, seed=5)["pose_deg"]
    print(f"pose error before {before:.4f} deg, after {after:.4f} deg")
    assert after < 0.8 * before, (before, after)


@pytest.mark.numerics
def test_a_window_of_three_is_the_three_view_problem(window):
    """Frames 0, 6 and 12 alone (the earlier triplet): one free view, and still a gradient."""
    three = type(window)(window.images[[0, 2, 4]], window.T_wc[[0, 2, 4]], window.K, window.kps, window.truth[[1, 3]],
                         window.visible[[1, 3]], window.points_w, window.sequence)
    net, tau = _network()
    loss, stats, report = window_loss(net, three, PoseTuningConfig(window=3, ce_weight=0.0), tau,
                                      np.random.default_rng(0))
    loss.backward()
    assert report.backward_ok is not False
    assert 0 < stats["pose_deg"] < 5.0


def test_held_out_change_is_paired_and_its_interval_covers_it():
    """Every window 10 % lower after: change of the mean -0.10 with a tight interval below 0
    (significant); after = before: change 0, not significant; the windows are grouped by sequence;
    one large error halved while the small ones grow by 20 %: the mean drops, the mean per-window
    change rises."""
    rng = np.random.default_rng(0)
    rows = [{"pose_deg": float(e), "sequence": f"office:{i % 5}"} for i, e in enumerate(rng.uniform(0.1, 1.0, 100))]
    before = {"per_window": rows}
    lower = held_out_change(before, {"per_window": [r | {"pose_deg": 0.9 * r["pose_deg"]} for r in rows]})
    assert lower["change"] == pytest.approx(-0.10) and lower["low"] == pytest.approx(-0.10)
    assert lower["significant"] and lower["sequences"] == 5 and lower["pairs"] == 100
    same = held_out_change(before, before)
    assert same["change"] == 0.0 and not same["significant"]
    noisy = held_out_change(before, {"per_window": [r | {"pose_deg": r["pose_deg"] * rng.uniform(0.8, 1.2)}
                                                    for r in rows]})
    assert noisy["low"] < noisy["change"] < noisy["high"] and not noisy["significant"]
    mixed_rows = [{"pose_deg": 10.0 if i == 0 else 0.1, "sequence": "office:0"} for i in range(5)]
    mixed = held_out_change({"per_window": mixed_rows},
                            {"per_window": [r | {"pose_deg": 5.0 if r["pose_deg"] == 10.0 else 0.12} for r in mixed_rows]})
    assert mixed["change"] == pytest.approx((5.0 + 4 * 0.12) / (10.0 + 4 * 0.1) - 1.0)
    assert mixed["per_window"]["change"] == pytest.approx((-0.5 + 4 * 0.2) / 5)


def test_config_is_checked():
    with pytest.raises(ConfigError, match="gap"):
        PoseTuningConfig(frames=5, gap=3)
    with pytest.raises(ConfigError, match="window"):
        PoseTuningConfig(window=2)
    with pytest.raises(ConfigError, match="window"):
        PoseTuningConfig(window=9)
    with pytest.raises(ConfigError, match="unknown keys"):
        PoseTuningConfig.from_dict({"stpes": 3})


def test_cli_pose_short_writes_loadable_weights(tmp_path):
    """`momentba train pose --short`: fine-tuned weights that the tracker loads, tau recalibrated,
    the held-out pose error before and after recorded, the log written."""
    import yaml

    from momentba_plugin.cli import main
    from momentba_plugin.frontend import SimilarityTracker

    assert main(["train", "pose", "--out", str(tmp_path), "--short", "--quiet"]) == 0
    meta = yaml.safe_load((tmp_path / "descriptor_net.yaml").read_text())
    tuning = meta["pose_tuning"]
    assert tuning["held_out_before"]["windows"] == tuning["held_out_after"]["windows"] == 1
    assert set(tuning["held_out_change"]) >= {"change", "low", "high", "significant"}
    assert 0 < meta["tau"] < 1
    assert (tmp_path / "pose_tuning_log.txt").read_text().count("\n") >= 6  # header + 3 steps + after
    tracker = SimilarityTracker("learned", num_features=50, weights=str(tmp_path))
    assert tracker.tau == meta["tau"]


def test_cli_pose_rejects_resume_bad_weights_and_unknown_config_keys(tmp_path, capsys):
    from momentba_plugin.cli import main

    assert main(["train", "pose", "--out", str(tmp_path), "--resume", "--quiet"]) == 2
    assert main(["train", "pose", "--out", str(tmp_path), "--weights", str(tmp_path / "none"), "--quiet"]) == 2
    bad = tmp_path / "tuning.yaml"
    bad.write_text("stpes: 3\n")
    capsys.readouterr()
    assert main(["train", "pose", "--out", str(tmp_path), "--config", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "stpes" in err


def test_fresh_window_check_of_a_network_against_itself_finds_no_change(tmp_path, capsys):
    """eval/pose_window_check.py with the shipped weights on both sides: the same windows and
    errors, so a change of exactly 0 and not significant."""
    from conftest import load_script

    config = tmp_path / "tuning.yaml"
    config.write_text("held_out: [office]\nheld_out_sequences: 2\nframes: 13\nwindow: 3\ngap: 6\n"
                      "points: 80\neval_windows: 2\nheld_out_stride: 1\n")
    check = load_script("eval/pose_window_check.py")
    assert check.main(["--weights", "handheld", "--base", "handheld", "--config", str(config), "--seed", "7"]) == 0
    out = capsys.readouterr().out
    assert "change of the mean (renders weigh equally): +0.0 %" in out and "significant: False" in out
    assert out.count("| base |") == 1 and out.count("| pose-tuned |") == 1
