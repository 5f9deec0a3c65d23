"""eval/isa_spread.py: runs of two settings are matched on (sequence, method, repeat); the relative
r_rel change and the position difference are those built into constructed output folders; the
reference's run-to-run spread counts only valid repeats; bad --run arguments are named."""
import csv

import numpy as np
import pytest

from conftest import load_script
from momentba_plugin.io.trajectory import write_tum

FIELDS = ["sequence_name", "method", "repeat", "valid", "frames_tracked", "r_rel", "run_dir"]


@pytest.fixture(scope="module")
def spread():
    return load_script("eval/isa_spread.py")


def _line(n: int, step: float) -> np.ndarray:
    """(n, 4, 4) T_wc moving `step` along x per frame."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = step * np.arange(n)
    return T


def _output_folder(root, runs):
    """A `momentba eval`-like folder: results.csv naming run folders relative to another directory
    (as eval does), and each run's trajectory.txt. runs: (method, repeat, valid, r_rel, T or None)."""
    root.mkdir()
    with open(root / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()
        for method, repeat, valid, r_rel, T in runs:
            name = f"{method}_r{repeat}"
            writer.writerow({"sequence_name": "S", "method": method, "repeat": repeat, "valid": valid,
                             "frames_tracked": 0 if T is None else len(T), "r_rel": r_rel,
                             "run_dir": f"elsewhere/out/S/{name}"})
            run = root / "S" / name
            run.mkdir(parents=True)
            if T is None:
                (run / "trajectory.txt").write_text("# timestamp tx ty tz qx qy qz qw\n")
            else:
                write_tum(run / "trajectory.txt", 0.1 * np.arange(len(T)), T)
    return root


def test_changes_and_position_differences_are_the_constructed_ones(spread, tmp_path):
    T = _line(10, 0.05)
    moved = T.copy()
    moved[7, :3, 3] += [0.0, 0.003, -0.004]  # 5 mm at one frame
    ref = _output_folder(tmp_path / "ref", [("ncc", 0, "True", 0.10, T), ("ncc", 1, "True", 0.12, T),
                                            ("orb", 0, "False", 1.0, None)])
    low = _output_folder(tmp_path / "low", [("ncc", 0, "True", 0.102, moved), ("ncc", 1, "True", 0.12, T),
                                            ("orb", 0, "False", 1.0, None)])
    settings = [("default", spread.read_runs(ref)), ("sse", spread.read_runs(low))]
    rows = {row["key"]: row for row in spread.compare(settings)}
    assert rows[("S", "ncc", 0)]["relative_change"] == pytest.approx(0.02, rel=1e-9)
    assert rows[("S", "ncc", 0)]["position_difference"] == pytest.approx(0.005, abs=1e-9)
    assert rows[("S", "ncc", 1)]["relative_change"] == 0.0
    assert rows[("S", "ncc", 1)]["position_difference"] == 0.0
    assert rows[("S", "orb", 0)]["position_difference"] == 0.0  # neither run has a pose
    # spread over the two valid ncc repeats (0.10, 0.12): std/mean with ddof=1; orb is not counted
    assert spread.seed_spread(settings[0][1])["S"] == pytest.approx(np.std([0.10, 0.12], ddof=1) / 0.11)
    table = spread.markdown(settings, list(rows.values()))
    assert "| S | 3 | 2.0e-02 |" in table


def test_a_run_only_one_setting_has_is_left_out_and_one_sided_poses_are_nan(spread, tmp_path):
    T = _line(6, 0.1)
    ref = _output_folder(tmp_path / "ref", [("ncc", 0, "True", 0.1, T), ("learned", 0, "True", 0.2, T)])
    low = _output_folder(tmp_path / "low", [("ncc", 0, "False", 0.0, None)])
    rows = spread.compare([("a", spread.read_runs(ref)), ("b", spread.read_runs(low))])
    assert [row["key"] for row in rows] == [("S", "ncc", 0)]
    assert np.isnan(rows[0]["position_difference"])


@pytest.mark.parametrize("argument, problem", [("sse", "expected NAME=DIR"), ("sse=", "expected NAME=DIR"),
                                               ("sse=/no/such/folder", "results.csv does not exist")])
def test_bad_run_arguments_are_named(spread, argument, problem, capsys):
    with pytest.raises(SystemExit):
        spread.main(["--run", argument, "--run", "x=y"])
    err = capsys.readouterr().err
    assert argument in err and problem in err
