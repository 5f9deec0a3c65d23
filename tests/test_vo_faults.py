"""Faults in a sequence (momentba_plugin/io/faults.py) and the fault runs' mechanics
(eval/fault_runs.py): the injected faults on a geometric sequence, the gap metrics against
closed-form trajectories, a corrupt PNG on disk, and one short fault run through the real tracker."""
import json
import logging

import numpy as np
import pytest

from conftest import load_script
from momentba_plugin.errors import ConfigError
from momentba_plugin.geometry.lie import se3_exp
from momentba_plugin.io import load_sequence
from momentba_plugin.io.faults import Fault, parse_fault, truncate_file
from momentba_plugin.io.synthetic import write_synthetic
from momentba_plugin.synth import render_sequence
from momentba_plugin.vo import config_from_dict
from momentba_plugin.vo.runner import run_sequence
from momentba_plugin.vo.simulation import GeometricWorld, geometric_sequence


@pytest.fixture(scope="module")
def fr():
    return load_script("eval/fault_runs.py")


@pytest.fixture(scope="module")
def seq():
    return geometric_sequence(GeometricWorld(30, seed=0))


def test_blackout_and_freeze_replace_images_and_keep_the_ground_truth(seq):
    for kind in ("blackout", "freeze"):
        bad = Fault(kind, 10, 5).apply(seq)
        assert len(bad) == 30 and bad.groundtruth is seq.groundtruth
        for i in range(30):
            f, g = bad[i], seq[i]
            assert f.index == i and f.timestamp == g.timestamp
            if i in range(10, 15):
                expected = np.zeros_like(g.image) if kind == "blackout" else seq[9].image
                np.testing.assert_array_equal(f.image, expected)
            else:
                np.testing.assert_array_equal(f.image, g.image)
        assert Fault(kind, 10, 5).gap() == (10, 15)


def test_dropped_frames_leave_a_gap_in_the_timestamps_only(seq):
    bad = Fault("drop", 10, 5).apply(seq)
    kept = [i for i in range(30) if not 10 <= i < 15]
    assert len(bad) == 25 and Fault("drop", 10, 5).gap() == (10, 10)
    np.testing.assert_array_equal(bad.timestamps, seq.timestamps[kept])
    np.testing.assert_array_equal(bad.groundtruth, seq.groundtruth[kept])
    for i, k in enumerate(kept):
        f = bad[i]
        assert f.index == i
        np.testing.assert_array_equal(f.image, seq[k].image)


def test_fault_specs_and_their_errors(seq):
    assert parse_fault("blackout:15", 60) == Fault("blackout", 60, 15)
    assert parse_fault("none", 60).apply(seq) is seq
    for bad in ("blackout", "blackout:x", "flood:3", "freeze:0"):
        with pytest.raises(ConfigError, match="fault"):
            parse_fault(bad, 60)
    with pytest.raises(ConfigError, match="only 30 frames"):
        Fault("blackout", 25, 5).apply(seq)


def test_gap_metrics_measure_a_known_scale_change_and_offset(fr):
    # ground truth: a curve; estimate: a similarity of it (scale 0.5) before the gap, scale 0.55
    # after it (ratio 1.1) and shifted by 0.3 m (in ground-truth units, after alignment)
    n = 60
    gt = np.stack([se3_exp(np.array([0.1 * i, 0.02 * i * i / n, 0.0, 0.0, 0.01 * i, 0.0])) for i in range(n)])
    S = se3_exp(np.array([1.0, -2.0, 0.5, 0.1, 0.2, -0.3]))
    idx = np.array([i for i in range(n) if not 30 <= i < 35])
    est = np.einsum("ij,njk->nik", S, gt[idx])
    after = idx >= 35
    est[:, :3, 3] -= S[:3, 3]
    est[~after, :3, 3] *= 0.5
    est[after, :3, 3] = 0.55 * est[after, :3, 3] + 0.5 * 0.3 * S[:3, 0]
    m = fr.gap_metrics(gt, est, idx, 30, 35)
    assert m["scale_ratio"] == pytest.approx(1.1, rel=1e-9)
    assert m["ate_before"] == pytest.approx(0.0, abs=1e-9)
    # after: positions scaled by 1.1 about the origin and shifted by 0.3 m
    p = gt[idx[after], :3, 3]
    expected = np.sqrt(np.mean(np.sum((0.1 * p + 0.3 * np.array([1.0, 0.0, 0.0])) ** 2, axis=1)))
    assert m["ate_after_before_alignment"] == pytest.approx(expected, rel=1e-9)
    assert m["poses_before"] == 30 and m["poses_after"] == 25


@pytest.fixture(scope="module")
def office_on_disk(tmp_path_factory):
    root = tmp_path_factory.mktemp("office") / "sequence"
    return write_synthetic(render_sequence("office", 32, seed=4), root, progress=False)  # a map from frame 14 on


@pytest.mark.numerics  # the ncc tracker on rendered images: make test-isa re-runs it
def test_a_corrupt_image_file_is_skipped_with_a_warning_naming_it(office_on_disk, tmp_path, caplog):
    broken = tmp_path / "broken"
    import shutil

    shutil.copytree(office_on_disk, broken)
    bad_file = broken / "images" / "000020.png"
    truncate_file(bad_file)
    seq = load_sequence(str(broken))
    with caplog.at_level(logging.WARNING, logger="momentba_plugin.vo.runner"):
        summary = run_sequence(seq, tmp_path / "out", config_from_dict({"frontend": {"num_features": 300}}),
                               quiet=True)
    assert any("frame 20" in r.getMessage() and str(bad_file) in r.getMessage() for r in caplog.records)
    data = json.loads((tmp_path / "out" / "run.json").read_text())
    assert data["status"] == "finished" and data["skipped_frame_indices"] == [20]
    assert data["frames_tracked"] + data["frames_lost"] + 1 == 32 and 20 not in data["frame_indices"]
    assert {19, 21} <= set(summary["frame_indices"]) and summary["counters"].get("losses", 0) == 0  # tracked across


@pytest.mark.numerics  # the ncc tracker on rendered images: make test-isa re-runs it
def test_a_short_blackout_is_relocalised_in_the_same_map(fr, office_on_disk, tmp_path):
    cfg = config_from_dict({"frontend": {"num_features": 300}})
    row = fr.run_one(office_on_disk, "blackout:4", 20, cfg, tmp_path)
    assert row["relocalised_frame_indices"] == [24] and row["new_maps"] == 0 and row["losses"] == 1
    assert row["frames_tracked"] == 28
    assert row["scale_ratio"] == pytest.approx(1.0, abs=0.15)
