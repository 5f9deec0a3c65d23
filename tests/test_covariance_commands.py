"""`momentba covstats` on rendered synthetic scenes (texture labels from the renderer), from the VO's
own tracker and settings, and `momentba calibrate`'s input checks (the fit itself:
tests/test_tau_calibration.py)."""
import contextlib
import io
import json

import numpy as np
import pytest

from conftest import textured_folder

from momentba_plugin.cli import main
from momentba_plugin.commands.covstats import MIXED, patch_label


def _covstats(args, out):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["covstats", *args, "--json", "--out", str(out), "--quiet"])
    assert rc == 0
    return json.loads(buf.getvalue())


@pytest.fixture(scope="module")
def boxes_stats(tmp_path_factory):
    """covstats (default: the VO's learned tracker, 1000 features) on the storage room's first frame
    pair (crates of every texture class: corner blobs and posters, edge boards and planks, repetitive
    checker, bricks and perforated metal)."""
    out = tmp_path_factory.mktemp("covstats")
    return _covstats(["synthetic:boxes:2", "--max-frames", "2"], out), out


def test_covstats_json_layout_markdown_and_histograms(boxes_stats):
    table, out = boxes_stats
    assert set(table) == {"corner", "edge", "repetitive", "flat"}
    for row in table.values():
        assert set(row) == {"trace", "trace_ba", "anisotropy", "entropy", "count"}
        if row["count"]:
            assert row["trace"]["q1"] <= row["trace"]["median"] <= row["trace"]["q3"]
    assert (out / "covstats_histograms.png").stat().st_size > 10_000
    assert (out / "covstats_calibration.png").stat().st_size > 10_000  # the scene has depth + poses
    saved = json.loads((out / "covstats.json").read_text())
    assert saved["classes"] == table and saved["mixed_excluded"] > 0
    md = (out / "covstats.md").read_text().splitlines()
    assert md[0].count("paper") == 3 and len(md) == 2 + len(table)
    for line in md[2:]:  # the paper's only known value, anisotropy medians 1.6-3.6; the rest n/a
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[3] == "n/a" and cells[6] == "1.6–3.6" and cells[8] == "n/a"


@pytest.mark.numerics
def test_covstats_uses_the_vo_tracker_and_settings(boxes_stats):
    """The settings are the VO's (VOConfig's front-end, learned, and its calibration), and the per-class
    medians are those of the VO's tracker output (`track` of the VO-built tracker, valid tracks) on the
    same pair, labelled by patch."""
    from momentba_plugin.evaluation.tracker_samples import make_vo_tracker
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.config import VOConfig

    table, out = boxes_stats
    st = json.loads((out / "covstats.json").read_text())["settings"]
    config = VOConfig().with_frontend("learned", "anisotropic")
    tracker, calibration = make_vo_tracker(config)
    assert st["frontend"] == "learned" and st["num_features"] == config.frontend.num_features
    assert st["tau"] == tracker.tau and st["calibration"] == (None if calibration is None else list(calibration))
    seq = load_sequence("synthetic:boxes:2")
    a, b = seq[0], seq[1]
    kps = tracker.detect(a.image)
    res = tracker.track(a.image, b.image, kps)
    label = patch_label(a.labels, kps)[res.valid]
    trace = np.trace(res.cov[res.valid], axis1=1, axis2=2)
    for k, name in enumerate(("flat", "corner", "edge", "repetitive")):
        assert table[name]["count"] == int((label == k).sum())
        if table[name]["count"]:
            # rel 1e-4: float32 traces of the same tracks computed in another batch (1.4e-6 apart
            # under make test-isa's settings, 0 with AVX2); a wrong tau or calibration moves it far more
            assert table[name]["trace"]["median"] == pytest.approx(np.median(trace[label == k]), rel=1e-4)


@pytest.mark.numerics
def test_covstats_corners_are_the_best_localised_and_edges_the_most_anisotropic(boxes_stats):
    """Geometry of the texture classes: a corner pins the match in both directions (smallest tr Σ),
    an edge only across itself (largest λmax/λmin, here by a factor of 2 at least; measured 8-9x for
    learned and 6x for ncc on boxes, room and corridor)."""
    table, _ = boxes_stats
    assert min(table[c]["count"] for c in ("corner", "edge", "repetitive")) >= 30
    med = {c: table[c]["trace"]["median"] for c in table}
    assert med["corner"] < min(med["edge"], med["repetitive"])
    an = {c: table[c]["anisotropy"]["median"] for c in ("corner", "edge", "repetitive")}
    assert an["edge"] > 2 * max(an["corner"], an["repetitive"])


def test_covstats_ncc_frontend_and_unlabelled_sequences(tmp_path, capsys):
    """--frontend ncc selects the VO's ncc tracker; a sequence without labels gives one class "all"."""
    folder = textured_folder(tmp_path / "imgs")
    table = _covstats([str(folder), "--frontend", "ncc", "--max-frames", "2", "--features", "80"], tmp_path / "o")
    assert set(table) == {"all"} and table["all"]["count"] > 20
    st = json.loads((tmp_path / "o" / "covstats.json").read_text())["settings"]
    assert st["frontend"] == "ncc" and st["num_features"] == 80 and st["calibration"] is None
    assert main(["covstats", str(folder), "--frontend", "ncc", "--max-frames", "2", "--features", "80", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "ncc tracker" in text and "stand-in" not in text and "1.6–3.6" in text
    assert "error vs predicted sigma: no true positions" in text and not (tmp_path / "o" / "covstats_calibration.png").exists()


def test_covstats_rejects_a_non_similarity_frontend(tmp_path, capsys):
    cfg = tmp_path / "orb.yaml"
    cfg.write_text("frontend:\n  kind: orb\n")
    assert main(["covstats", "synthetic:room:2", "--config", str(cfg), "--quiet"]) == 2
    assert "learned or ncc" in capsys.readouterr().err


def test_patch_label_marks_patches_that_straddle_classes():
    labels = np.zeros((20, 30), np.uint8)
    labels[:, 15:] = 2  # flat left half, edge right half
    kp = np.array([[5.0, 10.0], [12.0, 10.0], [20.0, 10.0], [11.4, 3.0], [0.0, 0.0]])
    got = patch_label(labels, kp, 4)
    assert got.tolist() == [0, MIXED, 2, MIXED, 0]  # x=11 sees column 15; the corner patch is clipped


def test_calibrate_rejects_sequences_without_ground_truth(tmp_path, capsys):
    import cv2

    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:06d}.png"), rng.integers(0, 255, (64, 80), dtype=np.uint8))
    (folder / "camera.yaml").write_text("fx: 50\nfy: 50\ncx: 40\ncy: 32\nwidth: 80\nheight: 64\n")
    rc = main(["calibrate", str(folder), "--out", str(tmp_path / "t.yaml"), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "lack depth or a ground-truth pose" in err and "calibrat" in err


def test_calibrate_rejects_kinds_without_tau(capsys):
    assert main(["calibrate", "synthetic:room:2:3", "--covariance", "constant", "--quiet"]) == 2
    assert "--covariance" in capsys.readouterr().err
