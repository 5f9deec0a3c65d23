"""`momentba run`: a real (small) run through the CLI, bad input, and SIGTERM in a subprocess."""
import json
import signal
import subprocess
import sys

import numpy as np
import pytest
from conftest import interrupt_when_written

from momentba_plugin.cli import main
from momentba_plugin.io.trajectory import read_trajectory

SMALL = "frontend:\n  kind: ncc\n  num_features: 120\ninitializer:\n  min_matches: 60\n"


def test_run_synthetic_through_the_cli(tmp_path, capsys):
    cfg = tmp_path / "small.yaml"
    cfg.write_text(SMALL)
    out = tmp_path / "out"
    rc = main(["run", "synthetic:room:14", "--out", str(out), "--config", str(cfg), "--cov", "isotropic"])
    assert rc == 0
    data = json.loads((out / "run.json").read_text())
    assert data["status"] == "finished" and data["frames_total"] == 14
    assert data["settings"]["frontend"] == "ncc" and data["settings"]["covariance"] == "isotropic"
    assert data["settings"]["config"]["frontend"]["num_features"] == 120
    t, T = read_trajectory(out / "trajectory.txt")
    assert len(T) == data["frames_tracked"] == len(data["frame_indices"])
    assert data["frames_tracked"] + data["frames_lost"] == 14
    assert "frames tracked" in capsys.readouterr().out


def test_bad_config_key_is_reported_with_file_and_key(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("tracking:\n  min_inlers: 10\n")
    rc = main(["run", "synthetic:room:5", "--out", str(tmp_path / "o"), "--config", str(cfg)])
    err = capsys.readouterr().err
    assert rc == 2 and "bad.yaml" in err and "tracking.min_inlers" in err


def test_missing_sequence_is_an_error(tmp_path, capsys):
    rc = main(["run", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "error" in capsys.readouterr().err


SIGTERM_SCRIPT = """
import sys
from momentba_plugin.vo import config_from_dict
from momentba_plugin.vo.runner import run_sequence
from momentba_plugin.vo.simulation import GeometricWorld, OracleTracker, geometric_sequence
world = GeometricWorld(3000, seed=0)
summary = run_sequence(geometric_sequence(world), sys.argv[1], config_from_dict({"frontend": {"num_features": 200}}),
                       quiet=True, tracker=OracleTracker(world))
sys.exit(0 if summary["status"] == "finished" else 130)
"""


def test_sigterm_leaves_a_valid_trajectory_of_the_frames_done(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", SIGTERM_SCRIPT, str(out)])
    traj = out / "trajectory.txt"
    rc = interrupt_when_written(proc, traj, 30, lambda: proc.send_signal(signal.SIGTERM))
    assert rc == 130
    data = json.loads((out / "run.json").read_text())
    assert data["status"] == "interrupted" and data["frames_processed"] < 3000
    t, T = read_trajectory(traj)  # parses: every line complete
    assert len(T) == data["frames_tracked"] == len(data["frame_indices"]) > 30
    assert np.all(np.diff(t) > 0)
