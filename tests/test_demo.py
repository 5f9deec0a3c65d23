"""`momentba demo`: a short version of the demo runs the three covariance modes, prints the table
and writes the plot and results.json."""
import json

from momentba_plugin.cli import main


def test_demo_short(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--frames", "24", "--features", "150", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    for mode in ("constant", "isotropic", "anisotropic"):
        assert f"| {mode} |" in text
    assert "r_rel (deg/frame)" in text
    data = json.loads((out / "results.json").read_text())
    assert set(data["rows"]) == {"constant", "isotropic", "anisotropic"}
    for row in data["rows"].values():
        assert row["frames_total"] == 24
    assert (out / "trajectories.png").stat().st_size > 1000
    for mode in data["rows"]:
        assert (out / mode / "trajectory.txt").exists()


def test_demo_rejects_too_few_frames(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--frames", "3"]) == 2
    assert "--frames" in capsys.readouterr().err
