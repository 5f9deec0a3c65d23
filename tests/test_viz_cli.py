"""`momentba viz covariances`: ellipses of the VO tracker's matches drawn on a frame."""
import re

import cv2
import numpy as np
import pytest

from conftest import textured_folder

from momentba_plugin.cli import main

SMALL_NCC = "frontend:\n  kind: ncc\n  num_features: 150\n"


@pytest.fixture
def small(tmp_path):
    cfg = tmp_path / "ncc.yaml"
    cfg.write_text(SMALL_NCC)
    return cfg


def test_viz_draws_the_valid_tracks_of_the_vo_tracker(tmp_path, small, capsys):
    """The count printed is that of the VO-built tracker's valid tracks 0 -> 1; the PNG has the frame
    with coloured (class) ellipses; --scale is stated."""
    from momentba_plugin.evaluation.tracker_samples import make_vo_tracker
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.config import load_config

    out = tmp_path / "cov.png"
    assert main(["viz", "covariances", "synthetic:boxes:2", "--frame", "1", "--config", str(small), "--scale", "3",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    m = re.search(r"\(from 0\): (\d+)/(\d+) tracks valid \(ncc,", text)
    assert m and "ellipses drawn × 3" in text, text
    tracker, _ = make_vo_tracker(load_config(small))
    seq = load_sequence("synthetic:boxes:2")
    kps = tracker.detect(seq[0].image)
    res = tracker.track(seq[0].image, seq[1].image, kps)
    assert (int(m.group(1)), int(m.group(2))) == (int(res.valid.sum()), len(kps))
    img = cv2.imread(str(out)).astype(int)
    assert img.shape[1] >= 800 and (np.abs(img[..., 2] - img[..., 1]) > 80).mean() > 0.002


def test_viz_frame_zero_is_tracked_from_frame_one_and_bad_frames_are_named(tmp_path, small, capsys):
    out = tmp_path / "f0.png"
    assert main(["viz", "covariances", "synthetic:boxes:2", "--frame", "0", "--config", str(small), "--out", str(out),
                 "--colour", "anisotropy"]) == 0
    assert "(from 1)" in capsys.readouterr().out and out.exists()
    assert main(["viz", "covariances", "synthetic:boxes:2", "--frame", "2", "--config", str(small)]) == 2
    assert "--frame" in capsys.readouterr().err
    assert main(["viz", "covariances", "synthetic:boxes:2", "--frame", "1", "--scale", "0"]) == 2
    assert "--scale" in capsys.readouterr().err


def test_viz_colour_by_label_needs_labels(tmp_path, capsys):
    folder = textured_folder(tmp_path / "imgs")
    assert main(["viz", "covariances", str(folder), "--frame", "1", "--frontend", "ncc", "--colour", "label",
                 "--out", str(tmp_path / "x.png")]) == 2
    assert "no texture labels" in capsys.readouterr().err
    assert main(["viz", "covariances", str(folder), "--frame", "1", "--frontend", "ncc", "--quiet",
                 "--out", str(tmp_path / "y.png")]) == 0
    assert (tmp_path / "y.png").exists() and capsys.readouterr().out == ""


def test_viz_training_draws_a_weights_folders_log_and_names_a_missing_one(tmp_path, capsys):
    from importlib import resources

    log = resources.files("momentba_plugin.weights") / "training_log.txt"
    out = tmp_path / "curve.png"
    assert main(["viz", "training", str(log), "--out", str(out)]) == 0
    assert cv2.imread(str(out)) is not None and "wrote" in capsys.readouterr().out
    assert main(["viz", "training", str(tmp_path / "missing.txt")]) == 2
    assert "LOG: no such file" in capsys.readouterr().err and not (tmp_path / "training_curve.png").exists()
