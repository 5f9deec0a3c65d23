"""`momentba covstats` on rendered synthetic scenes (texture labels from the renderer) and
`momentba calibrate`'s input checks (the fit itself: tests/test_tau_calibration.py)."""
import contextlib
import io
import json

import numpy as np
import pytest

from momentba_plugin.cli import main
from momentba_plugin.commands.covstats import MIXED, patch_label


@pytest.fixture(scope="module")
def boxes_stats(tmp_path_factory):
    """covstats on the storage room (crates of every texture class: corner blobs and posters, edge
    boards and planks, repetitive checker, bricks and perforated metal), first 3 frames."""
    out = tmp_path_factory.mktemp("covstats")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["covstats", "synthetic:boxes:3", "--max-frames", "3", "--json", "--out", str(out), "--quiet"])
    assert rc == 0
    return json.loads(buf.getvalue()), out


def test_covstats_json_layout_and_histograms(boxes_stats):
    table, out = boxes_stats
    assert set(table) == {"corner", "edge", "repetitive", "flat"}
    for row in table.values():
        assert set(row) == {"trace", "anisotropy", "entropy", "count"}
        if row["count"]:
            assert row["trace"]["q1"] <= row["trace"]["median"] <= row["trace"]["q3"]
    assert (out / "covstats_histograms.png").stat().st_size > 10_000
    saved = json.loads((out / "covstats.json").read_text())
    assert saved["classes"] == table and saved["mixed_excluded"] > 0


def test_covstats_trace_orders_corner_edge_repetitive(boxes_stats):
    table, _ = boxes_stats
    assert min(table[c]["count"] for c in ("corner", "edge", "repetitive")) >= 30
    med = {c: table[c]["trace"]["median"] for c in table}
    assert med["corner"] < med["edge"] < med["repetitive"]


def test_covstats_edge_has_the_highest_median_anisotropy(boxes_stats):
    table, _ = boxes_stats
    an = {c: table[c]["anisotropy"]["median"] for c in ("corner", "edge", "repetitive")}
    assert an["edge"] == max(an.values())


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
