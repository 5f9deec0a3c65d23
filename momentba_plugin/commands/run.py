"""`momentba run SEQUENCE --out DIR`: the monocular VO over a sequence.

Writes DIR/trajectory.txt (TUM, T_wc, one line per tracked frame, flushed as it goes),
DIR/keyframes.txt and DIR/run.json (see `momentba_plugin.vo.runner`). On a sequence with ground
truth it then prints the RPE summary (t_rel m/frame, r_rel deg/frame, delta 1, Sim(3)-aligned as the
paper's tables; ATE m; frames tracked) and draws DIR/trajectory.png (ground truth and the run,
Sim(3)-aligned, top view). Exit status 0 when the sequence was processed, 130 when interrupted (the
outputs then hold the frames done).
"""
from __future__ import annotations

FORMATS = ("auto", "euroc", "tartanair", "kitti", "tum", "folder", "synthetic")
#: = vo.config.FRONTENDS / COVARIANCES, spelled out so that `momentba --help` stays light
FRONTENDS = ("learned", "ncc", "orb")
COVARIANCES = ("anisotropic", "isotropic", "constant", "structure")


def add_arguments(parser):
    parser.add_argument("sequence", metavar="SEQUENCE", help="dataset folder or synthetic:SCENE[:frames[:seed]]")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--format", choices=FORMATS, default="auto", help="sequence format (default: detect)")
    parser.add_argument("--frontend", choices=FRONTENDS, default=None,
                        help="front-end (default: the config's, ncc without a config)")
    parser.add_argument("--cov", choices=COVARIANCES, default=None,
                        help="covariance mode (default: the config's, anisotropic without a config)")
    parser.add_argument("--config", default=None, help="YAML file with VO settings (see eval/configs/)")
    parser.add_argument("--max-frames", type=int, default=None, help="process at most N frames")


def _print_summary(summary: dict) -> None:
    t = summary["timings_ms_per_frame"]
    print(f"{summary['status']}: {summary['frames_tracked']}/{summary['frames_total']} frames tracked, "
          f"{summary['frames_lost']} lost, {summary['keyframes']} keyframes, "
          f"{summary['fps']:.1f} fps ({t['process']:.1f} ms/frame, loading {t['load']:.1f} ms/frame)")


def run(args) -> int:
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.config import VOConfig, load_config
    from momentba_plugin.vo.runner import run_sequence

    config = load_config(args.config) if args.config else VOConfig()
    config = config.with_frontend(args.frontend, args.cov)
    sequence = load_sequence(args.sequence, format=args.format)
    settings = {"sequence": args.sequence, "format": sequence.format, "frontend": config.frontend.kind,
                "covariance": config.frontend.covariance, "config_file": args.config, "max_frames": args.max_frames}
    summary = run_sequence(sequence, args.out, config, max_frames=args.max_frames, quiet=args.quiet,
                           settings=settings)
    if not args.quiet:
        _print_summary(summary)
    if sequence.groundtruth is not None and sequence.groundtruth_valid.any():
        _accuracy(sequence, args.out, f"{config.frontend.kind} {config.frontend.covariance}", args.quiet)
    return 0 if summary["status"] == "finished" else 130


def _accuracy(sequence, out, label: str, quiet: bool) -> None:
    """Print the RPE summary of the run in `out` against the sequence's ground truth and write
    out/trajectory.png."""
    import sys
    from pathlib import Path

    from momentba_plugin.errors import MomentBAError
    from momentba_plugin.evaluation.figures import trajectory_figure
    from momentba_plugin.vo.evaluation import evaluate_run

    try:
        r = evaluate_run(sequence, out)
        path = trajectory_figure(sequence, [(label, out)], Path(out) / "trajectory.png")
    except MomentBAError as exc:  # e.g. a trajectory without motion cannot be aligned: the run itself stands
        print(f"RPE: not computed: {exc}", file=sys.stderr)
        return
    if quiet:
        return
    tracked = f"{r['frames_tracked']}/{r['frames_total']} frames tracked"
    if r["t_rel"] is None:
        print(f"RPE: too few tracked frames with ground truth ({tracked})")
    else:
        print(f"RPE (delta 1 frame, Sim(3)-aligned): t_rel {r['t_rel']:.4g} m/frame, r_rel {r['r_rel']:.4g} deg/frame, "
              f"ATE {r['ate']:.4g} m; {tracked}")
    print(f"wrote {path}")
