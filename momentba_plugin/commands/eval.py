"""`momentba eval CONFIG --out DIR [--workers N] [--force]`: run an experiment and print its RPE table.

CONFIG is an experiment YAML (relative paths are taken from its folder; unknown keys are an error)::

    sequences:                                  # path: dataset folder or synthetic:SCENE:frames:seed
      - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
      - {path: "synthetic:hospital:60:0"}
    frontends: [ncc, learned]                   # orb runs once per sequence ("octave" weights)
    covariances: [constant, anisotropic]
    vo_config: default.yaml                     # optional VO config (file or mapping) for every run
    max_frames: null                            # optional: at most N frames per sequence
    delta: 1                                    # RPE frame distance

Writes DIR/<sequence>/<frontend>_<covariance>/ (trajectory.txt, keyframes.txt, run.json, as
`momentba run`), DIR/results.json and DIR/results.md, and prints the table: a row per sequence,
a column per front-end and covariance mode, cells r_rel deg/frame / t_rel m/frame (frames
tracked), then the r_rel change anisotropic vs constant. A finished run folder (same settings)
is scored without re-running unless --force. Examples: eval/experiments/example.yaml,
eval/experiments/shared_clips.yaml. See `momentba_plugin.vo.experiment`.
"""
from __future__ import annotations


def add_arguments(parser):
    parser.add_argument("config", metavar="CONFIG", help="experiment YAML (see eval/experiments/example.yaml)")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--workers", type=int, default=1,
                        help="run independent jobs in N processes (default 1: sequential)")
    parser.add_argument("--force", action="store_true", help="re-run finished run folders too")


def run(args) -> int:
    from momentba_plugin.vo.experiment import load_experiment, run_experiment, write_results

    exp = load_experiment(args.config)
    rows = run_experiment(exp, args.out, workers=args.workers, force=args.force, quiet=args.quiet)
    print(write_results(rows, args.out, source=str(args.config)))
    return 0 if all(r["status"] == "finished" for r in rows) else 130
