"""Fault runs: the VO on synthetic sequences with ground truth, with a fault in the middle
(blackout, freeze, dropped frames, a corrupt image file; `momentba_plugin.io.faults`), and what
it costs: frames tracked, where the VO relocalised or started a new map, the scale across the gap
and the ATE before and after it.

    python eval/fault_runs.py [--scenes hospital office] [--seed 4] [--frames 150] [--start 60]
                              [--faults none blackout:5 blackout:15 blackout:30 freeze:20 drop:5 corrupt]
                              [--frontend ncc] [--cov anisotropic] [--config YAML] [--out eval_out/fault_runs]

Each scene is written once with `momentba synth`'s writer (OUT/<scene>/sequence) and every run reads
it from there; 'corrupt' truncates the image file of frame START in a copy (the runner skips the
unreadable frame with a warning naming the file; run.json lists it). Each run's outputs stay in
OUT/<scene>/<fault>/ (trajectory.txt, run.json); OUT/results.json and OUT/results.md hold the table.

Columns: frames tracked of the sequence's; the frames relocalised (`relocalised_frame_indices`) and
new maps; the scale ratio = the estimate's scale (map units per ground-truth metre, from a Sim(3)
alignment) after the gap over that before it (1: the map kept its scale); ATE (m, RMSE) of the frames before the gap (their own Sim(3)
alignment), of the frames after it under the alignment of those before (a wrong scale or a jump
shows here), and of the whole run under one alignment. Frames inside the gap (a freeze's frames
are tracked as standing still) are in neither part.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
import json
import logging
import shutil
import sys
from pathlib import Path

import numpy as np

from momentba_plugin.io import load_sequence
from momentba_plugin.io.faults import parse_fault, truncate_file
from momentba_plugin.io.synthetic import write_synthetic
from momentba_plugin.io.trajectory import read_trajectory
from momentba_plugin.metrics import align_trajectory, ate
from momentba_plugin.synth import render_sequence
from momentba_plugin.vo.config import VOConfig, load_config
from momentba_plugin.vo.runner import run_sequence

DEFAULT_FAULTS = ["none", "blackout:5", "blackout:15", "blackout:30", "freeze:20", "drop:5", "corrupt"]
COLUMNS = ("scene", "fault", "tracked", "relocalised at", "new maps", "scale ratio", "ATE before (m)",
           "ATE after, before's alignment (m)", "ATE all (m)")


def _rmse(gt: np.ndarray, est: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((gt - est) ** 2, axis=1))))


def gap_metrics(gt: np.ndarray, T: np.ndarray, idx: np.ndarray, first_gap: int, first_after: int) -> dict:
    """Scale ratio and ATEs (module docstring) of the estimate `T` (M, 4, 4 T_wc) at frames `idx`
    against ground truth `gt` (N, 4, 4); None where a part has fewer than 3 poses."""
    before, after = idx < first_gap, idx >= first_after
    out = {"poses_before": int(before.sum()), "poses_after": int(after.sum()), "scale_ratio": None,
           "ate_before": None, "ate_after_before_alignment": None, "ate_all": None}
    if len(idx) >= 3:
        out["ate_all"] = ate(gt[idx], T)["rmse"]
    if before.sum() < 3:
        return out
    _, R, t, s = align_trajectory(gt[idx[before]], T[before], "sim3")
    out["ate_before"] = _rmse(gt[idx[before], :3, 3], s * T[before, :3, 3] @ R.T + t)
    if after.sum() >= 3:
        out["ate_after_before_alignment"] = _rmse(gt[idx[after], :3, 3], s * T[after, :3, 3] @ R.T + t)
        out["scale_ratio"] = s / align_trajectory(gt[idx[after]], T[after], "sim3")[3]
    return out


def faulty_sequence(folder: Path, text: str, start: int, work: Path):
    """(sequence, Fault-like gap (first gap frame, first frame after), label) for fault `text`."""
    if text == "corrupt":
        broken = work / "sequence_corrupt"
        if broken.exists():
            shutil.rmtree(broken)
        shutil.copytree(folder, broken)
        truncate_file(broken / "images" / f"{start:06d}.png")
        return load_sequence(str(broken), format="synthetic"), (start, start + 1), "corrupt file"
    fault = parse_fault(text, start)
    return fault.apply(load_sequence(str(folder), format="synthetic")), fault.gap(), fault.name


def run_one(folder: Path, text: str, start: int, config: VOConfig, work: Path) -> dict:
    seq, (first_gap, first_after), label = faulty_sequence(folder, text, start, work)
    out = work / text.replace(":", "_")
    summary = run_sequence(seq, out, config, quiet=True, settings={"fault": text, "fault_start": start})
    _, T = read_trajectory(out / "trajectory.txt")
    idx = np.asarray(summary["frame_indices"], int)
    row = {"fault": label, "frames_total": summary["frames_total"], "frames_tracked": summary["frames_tracked"],
           "relocalised_frame_indices": summary["relocalised_frame_indices"],
           "skipped_frame_indices": summary["skipped_frame_indices"],
           "new_maps": summary["counters"].get("new_maps", 0), "losses": summary["counters"].get("losses", 0),
           "gap": [first_gap, first_after]}
    row.update(gap_metrics(seq.groundtruth, T, idx, first_gap, first_after))
    return row


def _fmt(value, spec=".4f") -> str:
    return "–" if value is None else format(value, spec)


def markdown(rows: list) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + " --- |" * 2 + " ---: |" * (len(COLUMNS) - 2)]
    for r in rows:
        reloc = ", ".join(map(str, r["relocalised_frame_indices"])) or "–"
        lines.append(f"| {r['scene']} | {r['fault']} | {r['frames_tracked']}/{r['frames_total']} | {reloc} | "
                     f"{r['new_maps']} | {_fmt(r['scale_ratio'], '.3f')} | {_fmt(r['ate_before'])} | "
                     f"{_fmt(r['ate_after_before_alignment'])} | {_fmt(r['ate_all'])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["hospital", "office"])
    ap.add_argument("--seed", type=int, default=4, help="renderer seed (0-3 are used by the suites)")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--start", type=int, default=60, help="first frame of each fault")
    ap.add_argument("--faults", nargs="+", default=DEFAULT_FAULTS,
                    help="none, corrupt, or KIND:LENGTH with KIND blackout, freeze, drop")
    ap.add_argument("--frontend", default=None, help="front-end (default: the config's)")
    ap.add_argument("--cov", default=None, help="covariance mode (default: the config's)")
    ap.add_argument("--features", type=int, default=None, help="frontend.num_features (default: the config's)")
    ap.add_argument("--config", default=None, help="VO config YAML (default: built-in defaults)")
    ap.add_argument("--out", default="eval_out/fault_runs")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    config = (load_config(args.config) if args.config else VOConfig()).with_frontend(args.frontend, args.cov)
    if args.features is not None:
        config = replace(config, frontend=replace(config.frontend, num_features=args.features))
    out = Path(args.out)
    rows = []
    for scene in args.scenes:
        work = out / scene
        folder = work / "sequence"
        if not (folder / "groundtruth.txt").is_file():
            write_synthetic(render_sequence(scene, args.frames, seed=args.seed), folder, progress=False)
        for text in args.faults:
            row = {"scene": f"{scene} seed {args.seed}", **run_one(folder, text, args.start, config, work)}
            rows.append(row)
            print(markdown([row]).splitlines()[-1], flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    table = markdown(rows)
    (out / "results.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
