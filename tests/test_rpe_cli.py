"""`momentba rpe` end to end, against the real `evo_rpe` / `evo_ape` console scripts."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import data_path
from momentba_plugin.cli import main

pytest.importorskip("evo")
from evo.tools import file_interface  # noqa: E402

REL_TOL = 1e-6
STATS = ("rmse", "mean", "median", "std", "max", "min")


def evo_script(name):
    """Path of an evo console script next to this interpreter (the venv), else on PATH."""
    candidate = Path(sys.executable).with_name(name)
    path = str(candidate) if candidate.exists() else shutil.which(name)
    if path is None:
        pytest.skip(f"{name} console script not found")
    return path


def run_evo(tmp_path, script, *args):
    """Run an evo console script headless, with its settings in a private HOME; return its stats."""
    home = tmp_path / "home"
    home.mkdir(exist_ok=True)
    out = tmp_path / f"{script}_{len(list(tmp_path.glob('*.zip')))}.zip"
    env = dict(os.environ, HOME=str(home), MPLBACKEND="Agg")
    r = subprocess.run([evo_script(script), *map(str, args), "--save_results", str(out), "--no_warnings"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr + r.stdout
    return file_interface.load_res_file(str(out)).stats


def momentba_json(*args):
    r = subprocess.run([sys.executable, "-m", "momentba_plugin.cli", "rpe", *map(str, args), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def assert_close(ours, theirs, what):
    for k in STATS:
        assert ours[k] == pytest.approx(theirs[k], rel=REL_TOL, abs=0), f"{what} {k}: {ours[k]} vs evo {theirs[k]}"


def test_kitti_00_json_equals_evo_console_scripts(tmp_path):
    gt = data_path("trajectories", "KITTI_00_gt.txt")
    est = data_path("trajectories", "KITTI_00_ORB.txt")
    ours = momentba_json(gt, est)
    assert ours["pairs"] == 4540 and ours["delta"] == 1 and ours["align"] == "sim3"
    for key, relation in (("t_rel", "trans_part"), ("r_rel", "angle_deg"), ("r_rel_rad", "angle_rad")):
        theirs = run_evo(tmp_path, "evo_rpe", "kitti", gt, est, "-d", 1, "-u", "f", "-a", "-s", "-r", relation)
        assert_close(ours[key], theirs, f"evo_rpe -r {relation}")
    assert_close(ours["ate"], run_evo(tmp_path, "evo_ape", "kitti", gt, est, "-a", "-s"), "evo_ape")


def test_tum_association_equals_evo_console_script(tmp_path):
    gt = data_path("trajectories", "fr2_desk_groundtruth.txt")
    est = data_path("trajectories", "fr2_desk_ORB.txt")
    ours = momentba_json(gt, est, "--delta", 5, "--align", "se3")
    theirs = run_evo(tmp_path, "evo_rpe", "tum", gt, est, "-d", 5, "-u", "f", "-a", "-r", "trans_part")
    assert_close(ours["t_rel"], theirs, "evo_rpe tum -d 5 -a")
    assert ours["scale"] == 1.0


def test_table_output(capsys):
    gt = data_path("trajectories", "freiburg1_xyz-groundtruth.txt")
    est = data_path("trajectories", "freiburg1_xyz-rgbdslam.txt")
    assert main(["rpe", str(gt), str(est)]) == 0
    out = capsys.readouterr().out
    for row in ("t_rel (m)", "r_rel (deg)", "r_rel (rad)", "ATE (m)"):
        assert row in out
    assert "paired by timestamp" in out and "sim3" in out
    as_json = momentba_json(gt, est)
    rmse_row = next(line for line in out.splitlines() if line.startswith("t_rel (m)")).split()[2]
    assert float(rmse_row) == pytest.approx(as_json["t_rel"]["rmse"], rel=1e-5)


def write_kitti(path, T):
    np.savetxt(path, T[:, :3, :].reshape(len(T), 12))


def write_tum(path, stamps, n):
    rows = np.column_stack([stamps, np.arange(n), np.zeros((n, 2)), np.zeros((n, 3)), np.ones(n)])
    np.savetxt(path, rows)


def test_cli_choices_follow_the_library():
    from momentba_plugin.commands import rpe as command
    from momentba_plugin.io.trajectory import TRAJECTORY_FORMATS
    from momentba_plugin.metrics import ALIGN_MODES

    assert command.ALIGN_CHOICES == ALIGN_MODES
    assert set(command.FORMATS) == {"auto", *TRAJECTORY_FORMATS}


def test_errors_exit_2_with_a_message(tmp_path, capsys):
    T = np.tile(np.eye(4), (10, 1, 1))
    T[:, 0, 3] = np.arange(10.0)
    T[:, 1, 3] = np.arange(10.0) ** 2
    write_kitti(tmp_path / "a.txt", T)
    write_kitti(tmp_path / "b.txt", T[:8])
    assert main(["rpe", str(tmp_path / "a.txt"), str(tmp_path / "b.txt")]) == 2
    assert "paired by index" in capsys.readouterr().err

    assert main(["rpe", str(tmp_path / "a.txt"), str(tmp_path / "missing.txt")]) == 2
    assert "missing.txt" in capsys.readouterr().err

    assert main(["rpe", str(tmp_path / "a.txt"), str(tmp_path / "a.txt"), "--delta", "10"]) == 2
    assert "at least 11 poses" in capsys.readouterr().err

    write_tum(tmp_path / "c.txt", np.arange(10.0), 10)
    write_tum(tmp_path / "d.txt", np.arange(10.0) + 100.0, 10)
    assert main(["rpe", str(tmp_path / "c.txt"), str(tmp_path / "d.txt")]) == 2
    assert "associate" in capsys.readouterr().err
