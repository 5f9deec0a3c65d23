"""The BA's compiled core (`ba/_fastba.c`) beside its numpy reference, on the VO's own local BAs.

    .venv/bin/python benchmarks/bench_ba_core.py [SEQUENCE] [--frontend ncc] [--max-frames 120] [--repeat 3]

Runs the VO on SEQUENCE (default: the shared TartanAir hospital clip) once and keeps every local
BA it solves (the `solve_ba` keyword arguments of `vo/local_mapping.prepare_local_ba`), and the
pose-only problems of its tracking (`solve_pose`'s arguments); then solves all of them with the
numpy code (MOMENTBA_NO_FASTPATH=1) and with the compiled core, alternating path by path
--repeat times on one BLAS thread (as the VO's local BA runs). Prints the best mean ms per problem
of each path, the problem sizes, and the largest differences of the solutions between the paths.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

DEFAULT_SEQUENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "tartanair_hospital_P000"


def capture(sequence: str, frontend: str, max_frames: int):
    """(local BA jobs, pose-only jobs) the VO solves on the first max_frames frames of sequence."""
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo import local_mapping, tracking
    from momentba_plugin.vo.config import VOConfig
    from momentba_plugin.vo.runner import run_sequence

    ba_jobs, pose_jobs = [], []
    solver, solve_pose = local_mapping.run_solver, tracking.solve_pose

    def keep_ba(job):
        ba_jobs.append(job)
        return solver(job)

    def keep_pose(*args, **kwargs):
        pose_jobs.append((args, kwargs))
        return solve_pose(*args, **kwargs)

    local_mapping.run_solver, tracking.solve_pose = keep_ba, keep_pose
    try:
        with tempfile.TemporaryDirectory() as out:
            run_sequence(load_sequence(sequence), out, VOConfig().with_frontend(frontend, "anisotropic"),
                         max_frames=max_frames, quiet=True, settings={})
    finally:
        local_mapping.run_solver, tracking.solve_pose = solver, solve_pose
    return ba_jobs, pose_jobs


def solve_all(ba_jobs, pose_jobs, compiled: bool):
    """(seconds for the local BAs, seconds for the pose-only problems, their solutions)."""
    from momentba_plugin.ba import fastba, solve_ba, solve_pose

    if compiled:
        os.environ.pop("MOMENTBA_NO_FASTPATH", None)
    else:
        os.environ["MOMENTBA_NO_FASTPATH"] = "1"
    assert fastba.available() == compiled, "the compiled core is not built (pip install -e .)"
    t0 = time.perf_counter()
    ba = [solve_ba(**job) for job in ba_jobs]
    t1 = time.perf_counter()
    poses = [solve_pose(*args, **kwargs) for args, kwargs in pose_jobs]
    return t1 - t0, time.perf_counter() - t1, ba, poses


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequence", nargs="?", default=str(DEFAULT_SEQUENCE))
    p.add_argument("--frontend", default="ncc", choices=["ncc", "learned", "orb"])
    p.add_argument("--max-frames", type=int, default=120)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    from threadpoolctl import threadpool_limits

    ba_jobs, pose_jobs = capture(args.sequence, args.frontend, args.max_frames)
    if not ba_jobs:
        raise SystemExit(f"{args.sequence}: the VO solved no local BA in {args.max_frames} frames")
    obs = np.array([len(j["cam_idx"]) for j in ba_jobs])
    keyframes = [len(j["T_cw"]) for j in ba_jobs]
    print(f"{args.sequence}, {args.frontend}, {args.max_frames} frames: {len(ba_jobs)} local BAs ({min(keyframes)}-"
          f"{max(keyframes)} keyframes, median {int(np.median(obs))} observations), {len(pose_jobs)} pose-only problems")
    best = {False: [np.inf, np.inf], True: [np.inf, np.inf]}
    out = {}
    with threadpool_limits(1):
        for _ in range(args.repeat):
            for compiled in (False, True):
                t_ba, t_pose, ba, poses = solve_all(ba_jobs, pose_jobs, compiled)
                best[compiled] = [min(best[compiled][0], t_ba), min(best[compiled][1], t_pose)]
                out[compiled] = (ba, poses)
    print("| path | local BA (ms per BA) | pose-only (ms per problem) |\n|---|---:|---:|")
    for compiled, name in ((False, "numpy"), (True, "compiled core")):
        t_ba, t_pose = best[compiled]
        print(f"| {name} | {1e3 * t_ba / max(len(ba_jobs), 1):.2f} | {1e3 * t_pose / max(len(pose_jobs), 1):.3f} |")
    (ba0, pose0), (ba1, pose1) = out[False], out[True]
    d_pose = max((np.abs(a.T_cw - b.T_cw).max() for a, b in zip(ba0, ba1)), default=0.0)
    same = sum(a.iterations == b.iterations and np.array_equal(a.inliers, b.inliers) for a, b in zip(ba0, ba1))
    d_track = max((np.abs(a.T_cw - b.T_cw).max() for a, b in zip(pose0, pose1)), default=0.0)
    same_pose = sum(np.array_equal(a.inliers, b.inliers) for a, b in zip(pose0, pose1))
    print(f"local BA: {np.mean([r.iterations for r in ba1]):.1f} LM iterations on average")
    print(f"local BA: max |T_cw difference| {d_pose:.1e}, same iterations and inliers in {same} of {len(ba0)}; "
          f"pose-only: max |T_cw difference| {d_track:.1e}, same inliers in {same_pose} of {len(pose0)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
