"""Scoring a finished run against the sequence's ground truth, the way the paper's tables do:
relative pose error with delta = 1 frame after Sim(3) alignment (`momentba_plugin.metrics.rpe`),
t_rel in metres/frame (ground-truth units) and r_rel in degrees/frame."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from momentba_plugin.io.trajectory import read_trajectory
from momentba_plugin.metrics import ate, rpe


def load_run(out_dir):
    """(run.json dict, T_wc (M, 4, 4) of trajectory.txt, frame indices (M,))."""
    out = Path(out_dir)
    data = json.loads((out / "run.json").read_text())
    idx = np.asarray(data["frame_indices"], int)
    T = read_trajectory(out / "trajectory.txt")[1] if len(idx) else np.zeros((0, 4, 4))
    return data, T, idx


def evaluate_run(sequence, out_dir, delta: int = 1) -> dict:
    """RPE / ATE of the run in `out_dir` against `sequence.groundtruth` on the frames that have both
    an estimate and a ground-truth pose; None values where fewer than delta + 2 such frames exist."""
    data, T, idx = load_run(out_dir)
    result = {"frames_total": data["frames_total"], "frames_tracked": data["frames_tracked"],
              "tracked_fraction": data["frames_tracked"] / max(data["frames_total"], 1),
              "fps": data["fps"], "t_rel": None, "r_rel": None, "ate": None, "pairs": 0}
    if sequence.groundtruth is None or len(idx) == 0:
        return result
    valid = sequence.groundtruth_valid[idx]
    gt, est = sequence.groundtruth[idx[valid]], T[valid]
    if len(gt) < delta + 2:
        return result
    r = rpe(gt, est, delta=delta, align="sim3")
    result.update(t_rel=r["t_rel"]["mean"], r_rel=r["r_rel"]["mean"], pairs=r["pairs"],
                  ate=ate(gt, est, align="sim3")["rmse"])
    return result
