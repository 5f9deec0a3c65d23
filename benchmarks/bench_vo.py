"""VO frames per second with the per-stage table (ms per frame, from the runner's timings).

    .venv/bin/python benchmarks/bench_vo.py [SEQUENCE ...] [--frontend ncc learned] [--repeat 3]
                                            [--max-frames N] [--cov anisotropic]
                                            [--config default eval/configs/pipelined.yaml]

Default sequences: the TartanAir hospital clip (../shared/data/tartanair_hospital_P000, skipped when
absent) and synthetic:room:200:0. Each run is `run_sequence` into a temporary folder, exactly what
`momentba run SEQ --quiet` does; rows are the best (lowest process time) of --repeat runs, with the
CPU seconds of that whole run (loading included) beside its wall time (other jobs on the cores inflate the wall time first).
The load average is printed before and after. Several ``--config`` files (``default``: the built-in
settings) are compared side by side: their runs alternate (config A, B, A, B, ...), one row each.
With ``mapping.pipelined_ba`` the local BA runs in a worker: its column is then the worker's time
(off the main thread's path) and ``ba_wait`` the main thread's wait for it. Old vs new code: run this script twice, with
PYTHONPATH pointing at a `git worktree` of the old revision, one run right after the other (or
alternate them), and compare rows of the same load.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

STAGES = ("track", "pose", "mapping", "local_ba", "ba_wait", "prepare", "detect", "initialise")
TARTANAIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "tartanair_hospital_P000"


def load(config: str):
    """VOConfig of a YAML file, or the built-in defaults for "default"."""
    from momentba_plugin.vo.config import VOConfig, load_config

    return VOConfig() if config == "default" else load_config(config)


def run_once(sequence: str, frontend: str, cov: str, max_frames, config: str = "default"):
    """(summary of run_sequence, CPU seconds of the run (this process; a mapping worker process's
    are not counted))."""
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.runner import run_sequence

    config = load(config).with_frontend(frontend, cov)
    seq = load_sequence(sequence)
    with tempfile.TemporaryDirectory() as out:
        c0 = time.process_time()
        summary = run_sequence(seq, out, config, max_frames=max_frames, quiet=True, settings={"sequence": sequence})
        return summary, time.process_time() - c0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequences", nargs="*", help="dataset folders or synthetic:SCENE:frames:seed")
    p.add_argument("--frontend", nargs="+", default=["ncc"], choices=["ncc", "learned", "orb"])
    p.add_argument("--cov", default="anisotropic")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--config", nargs="+", default=["default"],
                   help="VO config YAML files compared side by side ('default': built-in settings)")
    args = p.parse_args(argv)
    for config in args.config:
        load(config)  # a bad file fails before any run
    sequences = args.sequences or ([str(TARTANAIR)] if TARTANAIR.exists() else []) + ["synthetic:room:200:0"]
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    header = ["sequence", "front-end", "config", "fps", "ms/frame", "CPU s", "keyframes", "frames"] + list(STAGES)
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for sequence in sequences:
        for frontend in args.frontend:
            runs = {config: [] for config in args.config}
            for _ in range(args.repeat):
                for config in args.config:
                    runs[config].append(run_once(sequence, frontend, args.cov, args.max_frames, config))
            for config, done in runs.items():
                summary, cpu = min(done, key=lambda r: r[0]["timings_ms_per_frame"]["process"])
                t = summary["timings_ms_per_frame"]
                row = [Path(sequence).name or sequence, frontend, Path(config).stem, f"{summary['fps']:.1f}",
                       f"{t['process']:.1f}", f"{cpu:.1f}", str(summary["keyframes"]),
                       f"{summary['frames_tracked']}/{summary['frames_total']}"]
                row += [f"{t.get(stage, 0.0):.1f}" for stage in STAGES]
                print("| " + " | ".join(row) + " |", flush=True)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
