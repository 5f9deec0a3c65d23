"""End-to-end runs of pyslam with MomentBA and with pyslam's own ORB2, side by side.

Runs ``python -m adapters.pyslam.run`` once per front-end / covariance mode / repeat (each in its
own process, under a timeout: pyslam leaves threads alive after an uncaught exception), checks that
every run finished, that every frame after the first tracked one has a pose and that MomentBA's
tracking started by ``--max-first-frame`` (pyslam's own ORB2, the baseline, is not held to it: its
initialisation varies from run to run, first pose at frame 2 or 12 on the KITTI clip), and prints RPE (delta 1 frame, Sim(3) alignment, ``momentba
rpe``) per run and mean ± std (min–max) over repeats; ``--common`` adds each run's RPE on the frames
that all runs posed (a front-end that tracks only an easy stretch is then compared on that stretch);
``--reuse`` re-reads the runs of an earlier call instead of running. Needs pyslam's environment (``source
$PYSLAM_HOME/env.sh``); ``make test-pyslam`` calls it on the shared KITTI clip.

    python eval/pyslam_e2e.py --dataset ../shared/data/kitti_odometry --out build/pyslam_e2e \\
        --frontends orb2 ncc learned --covs anisotropic constant --runs 3 --common --table table.md

Exit status 1 when a check fails (the table is printed first).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

#: the repository root: where the launcher's subprocesses run, and importable here (pyslam's venv
#: may hold MomentBA as an editable install of another checkout, or none)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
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
                   help="a MomentBA run fails when its first tracked frame comes later (default 10; "
                        "not applied to pyslam's ORB2)")
    p.add_argument("--config", default=None,
                   help="the launcher's --config YAML (GLOBAL_PARAMETERS for every run, TRACKER_OPTIONS for ncc / "
                        "learned), e.g. adapters/pyslam/weak_texture.yaml")
    p.add_argument("--timeout", type=float, default=1200.0, help="seconds per run")
    p.add_argument("--table", default=None, help="also write the table (markdown) here")
    p.add_argument("--reuse", action="store_true",
                   help="run nothing: re-read the run.json files an earlier call left in --out (same arguments)")
    p.add_argument("--common", action="store_true",
                   help="also RPE of every run on the frames that all runs with a pose posed (one contiguous range)")
    return p.parse_args(argv)


def runs_of(args):
    for frontend in args.frontends:
        for cov in (["-"] if frontend == "orb2" else args.covs):
            for k in range(args.runs):
                yield frontend, cov, k


def run_one(args, frontend, cov, k) -> tuple[dict | None, str | None]:
    """One launcher run (or, with --reuse, the run.json it left); returns (report or None, failure or None)."""
    out = run_folder(args, frontend, cov, k)
    if not args.reuse:
        cmd = [sys.executable, "-m", "adapters.pyslam.run", "--dataset", args.dataset, "--out", str(out),
               "--frontend", frontend, "--num-features", str(args.num_features), "--timeout", str(args.timeout)]
        if frontend != "orb2":
            cmd += ["--cov", cov]
        if args.max_frames is not None:
            cmd += ["--max-frames", str(args.max_frames)]
        if args.config is not None:
            cmd += ["--config", str(Path(args.config).resolve())]
        out.mkdir(parents=True, exist_ok=True)
        (out / "run.json").unlink(missing_ok=True)
        with open(out / "log.txt", "w") as logf:
            try:
                rc = subprocess.run(cmd, stdout=logf, stderr=subprocess.STDOUT, timeout=args.timeout + 60,
                                    cwd=ROOT).returncode
            except subprocess.TimeoutExpired:
                return None, f"did not finish in {args.timeout + 60:g} s (log: {out / 'log.txt'})"
        if rc != 0:
            return None, f"exit status {rc} (log: {out / 'log.txt'})"
    report_path = out / "run.json"
    if not report_path.is_file():
        return None, f"no {report_path}" + (" (--reuse reads the runs of an earlier call)" if args.reuse else "")
    report = json.loads(report_path.read_text())
    if report["first_pose_frame"] is None:
        return report, "no frame got a pose"
    if report["missing_after_first"]:
        return report, f"frames without a pose after frame {report['first_pose_frame']}: {report['missing_after_first']}"
    if frontend != "orb2" and report["first_pose_frame"] > args.max_first_frame:
        return report, f"first pose at frame {report['first_pose_frame']} (> --max-first-frame {args.max_first_frame})"
    return report, None


def run_folder(args, frontend, cov, k) -> Path:
    return Path(args.out) / f"{frontend}_{cov}_{k}"


def posed_frames(report) -> np.ndarray:
    """Frame indices with a pose, in trajectory.txt's row order (from run.json)."""
    first = report["first_pose_frame"]
    if first is None:
        return np.zeros(0, dtype=np.int64)
    return np.setdiff1d(np.arange(first, report["frames"]), report["missing_after_first"])


def common_frame_rpe(args, reports: dict) -> dict:
    """r_rel / t_rel rmse (RPE delta 1, Sim(3)) of each run on the frames that every run with a pose
    posed; {} when fewer than 3 such frames. reports: {(frontend, cov, k): run.json}."""
    from momentba_plugin.io import load_sequence
    from momentba_plugin.io.trajectory import read_tum
    from momentba_plugin.metrics import rpe

    posed = {key: posed_frames(r) for key, r in reports.items() if r is not None and r["frames_with_pose"] >= 3}
    if not posed:
        return {}
    common = posed[next(iter(posed))]
    for ids in posed.values():
        common = np.intersect1d(common, ids)
    if len(common) < 3 or np.any(np.diff(common) != 1):
        return {}
    seq = load_sequence(args.dataset)
    if seq.groundtruth is None:
        return {}
    stamps = np.asarray(seq.timestamps, dtype=np.float64)[common]
    out = {"frames": (int(common[0]), int(common[-1]))}
    for key in posed:
        t, T_wc = read_tum(run_folder(args, *key) / "trajectory.txt")
        rows = np.searchsorted(t, stamps)  # trajectory.txt carries the dataset's stamps (%.6f)
        if np.any(rows >= len(t)) or np.abs(t[np.minimum(rows, len(t) - 1)] - stamps).max() > 1e-4:
            raise SystemExit(f"{run_folder(args, *key)}/trajectory.txt: stamps do not match run.json's frames")
        r = rpe(seq.groundtruth[common], T_wc[rows], delta=1, align="sim3")
        out[key] = (r["r_rel"]["rmse"], r["t_rel"]["rmse"])
    return out


def fmt(x, spec=".4f"):
    return "—" if x is None or not np.isfinite(x) else format(x, spec)


def spread(values, spec=".4f") -> str:
    """'mean ± std (min–max)' of the finite values (std with ddof=1; '—' without any)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if len(v) == 0:
        return "—"
    std = np.std(v, ddof=1) if len(v) > 1 else float("nan")
    return f"{format(v.mean(), spec)} ± {fmt(std, spec)} ({format(v.min(), spec)}–{format(v.max(), spec)})"


def int_range(values) -> str:
    v = [int(x) for x in values if x is not None]
    return "—" if not v else (f"{min(v)}" if min(v) == max(v) else f"{min(v)}–{max(v)}")


def name_of(frontend, cov) -> str:
    return "pyslam ORB2" if frontend == "orb2" else f"MomentBA {frontend} {cov}"


def main(argv=None) -> int:
    args = parse_args(argv)
    rows, failures, reports = [], [], {}
    for frontend, cov, k in runs_of(args):
        report, failure = run_one(args, frontend, cov, k)
        reports[(frontend, cov, k)] = report
        rpe = (report or {}).get("rpe") or {}
        rows.append(f"| {name_of(frontend, cov)} | {k + 1} | {report['frames_with_pose'] if report else '—'}/"
                    f"{report['frames'] if report else '—'} | {report['first_pose_frame'] if report else '—'} | "
                    f"{fmt(rpe.get('r_rel_rmse_deg'))} | {fmt(rpe.get('t_rel_rmse'))} | {fmt(rpe.get('ate_rmse'))} | "
                    f"{fmt(report['seconds'] if report else None, '.0f')} | {(failure or 'ok')[:120]} |")
        print(rows[-1], flush=True)
        if failure:
            failures.append(f"{name_of(frontend, cov)} run {k + 1}: {failure}")
    common = common_frame_rpe(args, reports) if args.common else {}
    lines = [f"dataset {args.dataset}; config {args.config or 'none'}; RPE delta 1 frame, Sim(3) alignment "
             "(`momentba rpe`)", "",
             "| front-end in pyslam | run | frames with pose | first | r_rel rmse (deg) | t_rel rmse | ATE rmse | s | check |",
             "|---|---|---|---|---|---|---|---|---|", *rows, "",
             "| front-end in pyslam | runs with a pose | frames with a pose | first pose | r_rel rmse (deg), mean ± std "
             "(min–max) | t_rel rmse, mean ± std (min–max) |" + (" on frames {}–{}: r_rel | t_rel |".format(*common["frames"])
                                                               if common else ""),
             "|---|---|---|---|---|---|" + ("---|---|" if common else "")]
    groups = {}
    for key, report in reports.items():
        groups.setdefault(name_of(*key[:2]), []).append((key, report))
    for name, members in groups.items():
        reps = [r for _, r in members if r is not None]
        with_pose = [r for r in reps if r["first_pose_frame"] is not None]
        rpes = [r.get("rpe") or {} for r in with_pose]
        line = (f"| {name} | {len(with_pose)}/{len(members)} | {int_range(r['frames_with_pose'] for r in reps)} | "
                f"{int_range(r['first_pose_frame'] for r in with_pose)} | "
                f"{spread(x.get('r_rel_rmse_deg') for x in rpes)} | {spread(x.get('t_rel_rmse') for x in rpes)} |")
        if common:
            on = [common[key] for key, _ in members if key in common]
            line += f" {spread(a for a, _ in on)} | {spread(b for _, b in on)} |"
        lines.append(line)
    table = "\n".join(lines)
    print(table)
    if args.table:
        Path(args.table).write_text(table + "\n")
    for f in failures:
        print(f"FAILED: {f}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
