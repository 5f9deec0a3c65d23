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
(off the main thread's path) and ``ba_wait`` the main thread's wait for it. With
frames prepared ahead (``frontend.prepare_ahead``; by default the learned network's) ``prepare``
(grey, pyramid, network) runs on background threads, off the main thread's path, and
``prepare_wait`` is the main thread's wait for it. Old vs new code: run this script twice, with
PYTHONPATH pointing at a `git worktree` of the old revision, one run right after the other (or
alternate them), and compare rows of the same load.

``--targets`` runs issue #18's targets instead, side by side in one run (TARGETS below: TartanAir
P000 640x480 ncc synchronous >= 20 fps, ncc pipelined >= 30, learned (pipelined allowed) >= 20, KITTI
1226x370 learned >= 15), each with the previous default beside the keyframe-policy configs, and a
``target`` / ``met`` column per row:

    .venv/bin/python benchmarks/bench_vo.py --targets --repeat 2
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

STAGES = ("track", "pose", "mapping", "local_ba", "ba_wait", "prepare", "prepare_wait", "detect", "initialise",
          "relocalise")
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TARTANAIR = DATA / "tartanair_hospital_P000"
CONFIGS = Path(__file__).resolve().parents[1] / "eval" / "configs"
#: (sequence, front-end, target fps, what the target is, configs run side by side): the first config
#: of each row group is the default (synchronous local BA, keyframe_reference "last", one frame
#: prepared ahead with learned), the others the previous default (frames prepared in line; learned
#: groups), the pipelined BA and the keyframe policy's configs (docs/vo.md "Keyframes")
_DEFAULT, _PIPELINED = "default", str(CONFIGS / "pipelined.yaml")
_COVISIBLE, _BUSY = str(CONFIGS / "keyframe_covisible.yaml"), str(CONFIGS / "keyframe_busy_pipelined.yaml")
_IN_LINE = str(CONFIGS / "prepare_in_line.yaml")  # learned's default before frames were prepared ahead
TARGETS = [
    (str(TARTANAIR), "ncc", 20.0, "synchronous", [_DEFAULT, _COVISIBLE]),
    (str(TARTANAIR), "ncc", 30.0, "pipelined", [_PIPELINED, _BUSY]),
    (str(TARTANAIR), "learned", 20.0, "pipelined allowed", [_DEFAULT, _IN_LINE, _PIPELINED, _BUSY]),
    (str(DATA / "kitti_odometry"), "learned", 15.0, "pipelined allowed", [_DEFAULT, _IN_LINE, _PIPELINED, _BUSY]),
]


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
    p.add_argument("--targets", action="store_true",
                   help="issue #18's targets (TARGETS) instead of SEQUENCE x --frontend x --config")
    args = p.parse_args(argv)
    if args.targets:
        groups = [(seq, fe, f"{target:g} fps {what}", configs) for seq, fe, target, what, configs in TARGETS]
    else:
        sequences = args.sequences or ([str(TARTANAIR)] if TARTANAIR.exists() else []) + ["synthetic:room:200:0"]
        groups = [(seq, fe, None, args.config) for seq in sequences for fe in args.frontend]
    for config in {c for group in groups for c in group[3]}:
        load(config)  # a bad file fails before any run
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    header = ["sequence", "front-end", "config", "fps", "ms/frame", "CPU s", "keyframes", "culled", "frames"]
    header += list(STAGES) + (["target", "met"] if args.targets else [])
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for sequence, frontend, target, configs in groups:
        runs = {config: [] for config in configs}
        for _ in range(args.repeat):  # the configs alternate run by run
            for config in configs:
                runs[config].append(run_once(sequence, frontend, args.cov, args.max_frames, config))
        for config, done in runs.items():
            print("| " + " | ".join(_row(sequence, frontend, config, done, target)) + " |", flush=True)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


def _row(sequence: str, frontend: str, config: str, done: list, target) -> list:
    """The table row of the best (lowest process time) of `done` runs; with `target` ("N fps ...")
    its target and whether the fps meets it."""
    summary, cpu = min(done, key=lambda r: r[0]["timings_ms_per_frame"]["process"])
    t = summary["timings_ms_per_frame"]
    row = [Path(sequence).name or sequence, frontend, Path(config).stem, f"{summary['fps']:.1f}",
           f"{t['process']:.1f}", f"{cpu:.1f}", str(summary["keyframes"]),
           str(summary["counters"].get("keyframes_culled", 0)), f"{summary['frames_tracked']}/{summary['frames_total']}"]
    row += [f"{t.get(stage, 0.0):.1f}" for stage in STAGES]
    if target is not None:
        row += [target, "yes" if summary["fps"] >= float(target.split()[0]) else "no"]
    return row


if __name__ == "__main__":
    raise SystemExit(main())
