"""Fine-tuning the learned tracker through the BA (momentba_plugin.train.pose_tuning).

Ground truth: synthetic renders (depth + poses). The checks: the pose loss reaches the network's
parameters through ba_layer (finite, non-zero), and a few optimiser steps on one triplet lower that
triplet's pose error (fails if the gradient through the BA had the wrong sign or were noise).
"""
import warnings

import numpy as np
import pytest
import torch

from momentba_plugin import synth
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.learned import load_network
from momentba_plugin.train.pose_tuning import PoseTuningConfig, make_triplet, pose_errors, triplet_loss


@pytest.fixture(scope="module")
def triplet():
    seq = synth.render_sequence("room", 13, seed=3, width=320, height=240)
    frames = [seq.render(i) for i in (0, 6, 12)]
    trip = make_triplet(frames, seq.T_wc[[0, 6, 12]], seq.camera, 120)
    assert trip is not None and len(trip.kps) >= 40
    return trip


def _network():
    net, meta = load_network()
    return net.train(), float(meta["tau"])


def test_pose_loss_reaches_the_network_through_the_ba(triplet):
    net, tau = _network()
    cfg = PoseTuningConfig(ce_weight=0.0, points=120)
    loss, stats, report = triplet_loss(net, triplet, cfg, tau, np.random.default_rng(0))
    loss.backward()
    assert report.backward_ok is not False, report.messages
    grads = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
    assert torch.isfinite(grads).all()
    assert grads.abs().sum() > 0
    assert 0 < stats["pose_deg"] < 5.0  # BA from near the truth with mostly correct tracks


def test_optimising_the_pose_loss_lowers_it(triplet):
    net, tau = _network()
    cfg = PoseTuningConfig(ce_weight=0.0, points=120, max_offset=0.0)
    before = pose_errors(net, [triplet], cfg, tau, seed=5)["pose_deg"]
    opt = torch.optim.Adam(net.parameters(), lr=3e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for step in range(12):
            loss, _, _ = triplet_loss(net, triplet, cfg, tau, np.random.default_rng([5, 0]))
            opt.zero_grad()
            loss.backward()
            opt.step()
    after = pose_errors(net, [triplet], cfg, tau, seed=5)["pose_deg"]
    print(f"pose error before {before:.4f} deg, after {after:.4f} deg")
    assert after < 0.8 * before, (before, after)


def test_config_is_checked():
    with pytest.raises(ConfigError, match="gap"):
        PoseTuningConfig(frames=5, gap=3)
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
    assert tuning["held_out_before"]["triplets"] == tuning["held_out_after"]["triplets"] == 1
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
