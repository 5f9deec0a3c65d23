"""End-to-end runs of pyslam with MomentBA and with pyslam's own ORB2, side by side.

Runs ``python -m adapters.pyslam.run`` once per front-end / covariance mode / repeat (each in its
own process, under a timeout: pyslam leaves threads alive after an uncaught exception), checks that
every run finished, that every frame after the first tracked one has a pose and that tracking
started by ``--max-first-frame``, and prints RPE (delta 1 frame, Sim(3) alignment, ``momentba
rpe``) per run and the median over repeats. Needs pyslam's environment (``source
$PYSLAM_HOME/env.sh``); ``make test-pyslam`` calls it on the shared KITTI clip.

    python eval/pyslam_e2e.py --dataset ../shared/data/kitti_odometry --out build/pyslam_e2e \\
        --frontends orb2 ncc learned --covs anisotropic constant --runs 3 --table table.md

Exit status 1 when a check fails (the table is printed first).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

FRONTENDS = ("orb2", "ncc", "learned")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="dataset folder (KITTI odometry or TartanAir)")
    p.add_argument("--out", required=True, help="folder for one sub-folder per run")
    p.add_argument("--frontends", nargs="+", choices=FRONTENDS, default=list(FRONTENDS))
    p.add_argument("--covs", nargs="+", default=["anisotropic"], help="MomentBA covariance modes")
    p.add_argument("--runs", type=int, default=1, help="repeats of each (pyslam is not deterministic)")
    p.add_argument("--num-features", type=int, default=2000)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--max-first-frame", type=int, default=10,
                   help="a run fails when its first tracked frame comes later (default 10)")
    p.add_argument("--timeout", type=float, default=1200.0, help="seconds per run")
    p.add_argument("--table", default=None, help="also write the table (markdown) here")
    return p.parse_args(argv)


def runs_of(args):
    for frontend in args.frontends:
        for cov in (["-"] if frontend == "orb2" else args.covs):
            for k in range(args.runs):
                yield frontend, cov, k


def run_one(args, frontend, cov, k) -> tuple[dict | None, str | None]:
    """One launcher run; returns (run.json contents or None, failure or None)."""
    out = Path(args.out) / f"{frontend}_{cov}_{k}"
    cmd = [sys.executable, "-m", "adapters.pyslam.run", "--dataset", args.dataset, "--out", str(out),
           "--frontend", frontend, "--num-features", str(args.num_features), "--timeout", str(args.timeout)]
    if frontend != "orb2":
        cmd += ["--cov", cov]
    if args.max_frames is not None:
        cmd += ["--max-frames", str(args.max_frames)]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "log.txt", "w") as logf:
        try:
            rc = subprocess.run(cmd, stdout=logf, stderr=subprocess.STDOUT, timeout=args.timeout + 60).returncode
        except subprocess.TimeoutExpired:
            return None, f"did not finish in {args.timeout + 60:g} s (log: {out / 'log.txt'})"
    report_path = out / "run.json"
    if rc != 0 or not report_path.is_file():
        return None, f"exit status {rc} (log: {out / 'log.txt'})"
    report = json.loads(report_path.read_text())
    if report["first_pose_frame"] is None:
        return report, "no frame got a pose"
    if report["missing_after_first"]:
        return report, f"frames without a pose after frame {report['first_pose_frame']}: {report['missing_after_first']}"
    if report["first_pose_frame"] > args.max_first_frame:
        return report, f"first pose at frame {report['first_pose_frame']} (> --max-first-frame {args.max_first_frame})"
    return report, None


def fmt(x, spec=".4f"):
    return "—" if x is None or not np.isfinite(x) else format(x, spec)


def main(argv=None) -> int:
    args = parse_args(argv)
    rows, failures, groups = [], [], {}
    for frontend, cov, k in runs_of(args):
        report, failure = run_one(args, frontend, cov, k)
        rpe = (report or {}).get("rpe") or {}
        name = "pyslam ORB2" if frontend == "orb2" else f"MomentBA {frontend} {cov}"
        rows.append(f"| {name} | {k + 1} | {report['frames_with_pose'] if report else '—'}/"
                    f"{report['frames'] if report else '—'} | {report['first_pose_frame'] if report else '—'} | "
                    f"{fmt(rpe.get('r_rel_rmse_deg'))} | {fmt(rpe.get('t_rel_rmse'))} | {fmt(rpe.get('ate_rmse'))} | "
                    f"{fmt(report['seconds'] if report else None, '.0f')} | {failure or 'ok'} |")
        print(rows[-1], flush=True)
        groups.setdefault(name, []).append(rpe.get("r_rel_rmse_deg", np.nan))
        if failure:
            failures.append(f"{name} run {k + 1}: {failure}")
    lines = [f"dataset {args.dataset}; RPE delta 1 frame, Sim(3) alignment (`momentba rpe`)", "",
             "| front-end in pyslam | run | frames with pose | first | r_rel rmse (deg) | t_rel rmse | ATE rmse | s | check |",
             "|---|---|---|---|---|---|---|---|---|", *rows, "",
             "| front-end in pyslam | runs | r_rel rmse median (deg) | min | max |", "|---|---|---|---|---|"]
    for name, values in groups.items():
        v = np.asarray(values, dtype=float)
        ok = v[np.isfinite(v)]
        lines.append(f"| {name} | {len(ok)}/{len(v)} | {fmt(np.median(ok) if len(ok) else None)} | "
                     f"{fmt(ok.min() if len(ok) else None)} | {fmt(ok.max() if len(ok) else None)} |")
    table = "\n".join(lines)
    print(table)
    if args.table:
        Path(args.table).write_text(table + "\n")
    for f in failures:
        print(f"FAILED: {f}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
