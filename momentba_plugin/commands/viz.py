"""`momentba viz covariances SEQUENCE --frame K [--out PNG]`: the match covariances drawn on a frame;
`momentba viz training LOG [--out PNG]`: a `momentba train descriptors` log drawn as its curves.

The VO's own tracker and settings (`VOConfig`, or `--config YAML`; front-end learned unless
`--frontend ncc` or the config names another) detect keypoints in frame K-1 and track them into
frame K (frame 0: from frame 1 into frame 0), with zero-motion search centres (the tracker's
coarse-to-fine search finds the motion). The valid tracks' 95 % ellipses (chi² 2 dof) of the
tracker's covariance (px² of frame K) are drawn at their matches on frame K, their axes multiplied
by `--scale` (default: a round factor that makes the median ellipse visible; printed in the
legend), coloured by the texture class under the keypoint where the sequence has labels (synthetic
scenes), else by the anisotropy λmax/λmin.
"""
from __future__ import annotations

import argparse

FORMATS = ("auto", "euroc", "tartanair", "kitti", "tum", "folder", "synthetic")


def add_arguments(parser):
    sub = parser.add_subparsers(dest="what", metavar="WHAT", required=True)
    p = sub.add_parser("covariances", help="covariance ellipses of the VO tracker's matches drawn on a frame",
                       description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", metavar="SEQUENCE", help="dataset folder or synthetic:SCENE[:frames[:seed]]")
    p.add_argument("--frame", type=int, required=True, metavar="K", help="frame to draw on (tracked from K-1)")
    p.add_argument("--out", metavar="PNG", default=None, help="image to write (default covariances_K.png)")
    p.add_argument("--frontend", choices=("learned", "ncc"), default=None,
                   help="tracker (default: the config's, learned without a config)")
    p.add_argument("--config", metavar="YAML", default=None, help="VO settings (as `momentba run --config`)")
    p.add_argument("--format", choices=FORMATS, default="auto", help="sequence format (default: detect)")
    p.add_argument("--scale", type=float, default=None, metavar="S",
                   help="ellipse axes drawn S times their size (default: a round factor that makes them visible)")
    p.add_argument("--colour", choices=("auto", "label", "anisotropy"), default="auto",
                   help="colour by texture class (label; needs labels/) or anisotropy (auto: label when present)")
    p.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no messages")
    t = sub.add_parser("training", help="a training_log.txt drawn as its curves (loss terms, argmax accuracy)")
    t.add_argument("log", metavar="LOG", help="training_log.txt of `momentba train descriptors` (e.g. a weights folder's)")
    t.add_argument("--out", metavar="PNG", default="training_curve.png", help="image to write (default training_curve.png)")
    t.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no messages")


def covariance_frame(sequence, frame: int, config):
    """(tracker, ref index, TrackResult of frame ref -> frame, keypoints in ref, frame K's Frame,
    labels (N,) int8 or None) for drawing the covariances on `frame` (see the module docstring)."""
    import numpy as np

    from momentba_plugin.errors import ConfigError
    from momentba_plugin.evaluation.tracker_samples import make_vo_tracker, patch_label

    n = len(sequence)
    if n < 2:
        raise ConfigError(f"sequence '{sequence.name}': needs at least 2 frames to track, has {n}")
    if not 0 <= frame < n:
        raise ConfigError(f"--frame: expected 0 <= K < {n} (frames of '{sequence.name}'), got {frame}")
    ref = frame - 1 if frame >= 1 else 1
    tracker, _ = make_vo_tracker(config)
    a, b = sequence[ref], sequence[frame]
    kps = np.asarray(tracker.detect(a.image), np.float64).reshape(-1, 2)
    res = tracker.track(a.image, b.image, kps)
    labels = None if a.labels is None or not len(kps) else patch_label(a.labels, kps)
    return tracker, ref, res, kps, b, labels


def run(args) -> int:
    if args.what == "training":
        return _run_training(args)
    return _run_covariances(args)


def _run_training(args) -> int:
    from pathlib import Path

    from momentba_plugin.errors import ConfigError
    from momentba_plugin.evaluation.figures import plot_training_curve

    if not Path(args.log).is_file():
        raise ConfigError(f"LOG: no such file: {args.log}")
    out = plot_training_curve(args.log, args.out)
    if not getattr(args, "quiet", False):
        print(f"wrote {out}")
    return 0


def _run_covariances(args) -> int:
    import numpy as np

    from momentba_plugin.errors import ConfigError
    from momentba_plugin.evaluation.figures import ellipse_axes, plot_covariance_ellipses, visible_scale
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.config import VOConfig, load_config

    if args.scale is not None and not args.scale > 0:
        raise ConfigError(f"--scale: expected a number > 0, got {args.scale}")
    config = load_config(args.config) if args.config else VOConfig()
    kind = args.frontend or (config.frontend.kind if args.config else "learned")
    if kind not in ("learned", "ncc"):
        raise ConfigError(f"--frontend / {args.config}: covariance ellipses need a similarity tracker "
                          f"(learned or ncc), got {kind!r}")
    config = config.with_frontend(kind)
    sequence = load_sequence(args.sequence, format=args.format)
    tracker, ref, res, kps, frame, labels = covariance_frame(sequence, args.frame, config)
    ok = np.asarray(res.valid, bool)
    if args.colour == "label" and labels is None:
        raise ConfigError(f"--colour label: sequence '{sequence.name}' has no texture labels (labels/)")
    labels = None if args.colour == "anisotropy" or labels is None else labels[ok]
    cov = np.asarray(res.cov, float)[ok]
    scale = args.scale or visible_scale(cov, sequence.camera.width)
    out = args.out or f"covariances_{args.frame}.png"
    title = (f"{sequence.name}, frame {args.frame} (tracked from {ref}): {int(ok.sum())} valid tracks, {kind} "
             f"tracker, {config.frontend.covariance} covariance, 95 % ellipses × {scale:g}")
    plot_covariance_ellipses(frame.image, np.asarray(res.kps, float)[ok], cov, out, scale=scale, labels=labels,
                             title=title)
    if not getattr(args, "quiet", False):
        major, minor, _ = ellipse_axes(cov)
        aniso = (major / np.maximum(minor, 1e-12)) ** 2
        trace = np.trace(cov, axis1=1, axis2=2)
        print(f"{sequence.name} frame {args.frame} (from {ref}): {int(ok.sum())}/{len(kps)} tracks valid "
              f"({kind}, tau={tracker.tau:g}); median tr Σ {np.median(trace):.3g} px², median λmax/λmin "
              f"{np.median(aniso):.3g}; ellipses drawn × {scale:g}" if ok.any() else
              f"{sequence.name} frame {args.frame}: no valid track")
        print(f"wrote {out}")
    return 0
