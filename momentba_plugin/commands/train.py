"""`momentba train descriptors|pose --out DIR [--steps N] [--seed S] [--resume] [--short] [--config YAML] [--weights DIR]`

descriptors: trains the learned tracker's network on synthetic pairs and, where the config names
`real_images`, on homography pairs of real frames (never on the evaluation clips), from scratch or
from `init_weights`, then calibrates the softmax temperature tau on held-out synthetic pairs (NEES ~ 2;
or ships the tau learned by the moment NLL, `tau_from: nll`) and writes DIR/descriptor_net.pt, DIR/descriptor_net.yaml (network, tau, training config) and
DIR/training_log.txt, drawn as DIR/training_curve.png. Copy the first three files into
momentba_plugin/weights/ to ship them.

pose: fine-tunes trained weights (--weights DIR, default the shipped ones) through the
differentiable BA (`train.pose_tuning`: pose error of the free views of a 5-frame window BA weighted
by the moment covariances), recalibrates tau the same way, and writes the same three files
(pose_tuning_log.txt instead of training_log.txt) with the held-out pose error before and after
over up to 120 fixed held-out windows and its change with a 95 % bootstrap interval.
"""
from __future__ import annotations

import logging

log = logging.getLogger(__name__)

#: the training curve written beside training_log.txt
CURVE = "training_curve.png"


def add_arguments(parser):
    parser.add_argument("what", choices=["descriptors", "pose"],
                        help="descriptors: train the network (from scratch, or from the config's init_weights); "
                             "pose: fine-tune it through the BA")
    parser.add_argument("--out", required=True, help="output folder (checkpoints, weights, config, log)")
    parser.add_argument("--steps", type=int, default=None,
                        help="optimiser steps (descriptors: default 3000, 150 with --short; pose: 150, 3 with --short)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the network init and of every batch")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.pt")
    parser.add_argument("--short", action="store_true", help="a 1-2 minute run (tests, smoke checks)")
    parser.add_argument("--config", default=None,
                        help="YAML of TrainConfig (descriptors) or PoseTuningConfig (pose) fields overriding the defaults")
    parser.add_argument("--weights", default=None, help="pose: folder with the weights to fine-tune (default: the shipped ones); "
                             "descriptors: weights to start from (init_weights; default: random init)")


def run(args) -> int:
    from momentba_plugin.errors import ConfigError
    from momentba_plugin.yamlfile import read_yaml

    overrides = {}
    if args.config:
        overrides = read_yaml(args.config, "--config training file") or {}
        if not isinstance(overrides, dict):
            raise ConfigError(f"--config {args.config}: expected a mapping of training config fields")
    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps: expected >= 1, got {args.steps}")
    if args.what == "pose":
        return _run_pose(args, overrides)
    if args.weights is not None:
        overrides["init_weights"] = args.weights
    return _run_descriptors(args, overrides)


def _source(args) -> str:
    """What a bad config key is reported against: the --config file, or the defaults + options."""
    return f"--config {args.config}" if args.config else f"momentba train {args.what} options"


def _progress(args) -> bool:
    import sys

    return not args.quiet and sys.stderr.isatty()


def _run_descriptors(args, overrides) -> int:
    from momentba_plugin.train.descriptors import TrainConfig, train, write_config

    if args.short:
        overrides = {"steps": 150, "batch": 4, "points": 64, "checkpoint_every": 50, "log_every": 25,
                     **overrides}
    overrides["seed"] = args.seed
    if args.steps is not None:
        overrides["steps"] = args.steps
    cfg = TrainConfig.from_dict(overrides, _source(args))
    progress = _progress(args)
    model = train(cfg, args.out, resume=args.resume, progress=progress)
    from pathlib import Path

    from momentba_plugin.evaluation.figures import plot_training_curve
    from momentba_plugin.train.calibrate import calibrate_tau
    from momentba_plugin.train.descriptors import LOG

    plot_training_curve(Path(args.out) / LOG, Path(args.out) / CURVE)

    pairs = 8 if args.short else 48
    tau, report = calibrate_tau(model.net, seed=cfg.seed + 10_000, pairs=pairs, progress=progress)
    trained = model.covariance_settings()
    if cfg.tau_from == "nll":
        tau = trained["tau"]
    write_config(args.out, cfg, tau, {"calibration": report, "covariance_as_trained": trained})
    log.info("wrote %s (tau = %.4f from %s; NEES-fit tau on held-out procedural pairs %.4f, NEES %.2f there)",
             args.out, tau, cfg.tau_from, report["tau_nees"], report["nees_mean"])
    return 0


def _run_pose(args, overrides) -> int:
    from pathlib import Path

    import torch
    import yaml

    from momentba_plugin.errors import ConfigError
    from momentba_plugin.frontend.learned import CONFIG_FILE, WEIGHTS_FILE, load_network
    from momentba_plugin.train.calibrate import calibrate_tau
    from momentba_plugin.train.pose_tuning import LOG, PoseTuningConfig, tune, without_rows

    if args.resume:
        raise ConfigError("--resume: `momentba train pose` keeps no checkpoints (a run takes minutes); run it again")
    if args.short:
        overrides = {"steps": 3, "sequences": 1, "held_out_sequences": 1, "frames": 13, "points": 80, "eval_windows": 1,
                     "log_every": 1, "scenes": ["room"], "held_out": ["office"], **overrides}
    overrides["seed"] = args.seed
    if args.steps is not None:
        overrides["steps"] = args.steps
    cfg = PoseTuningConfig.from_dict(overrides, _source(args))
    net, meta = load_network(args.weights)
    progress = _progress(args)
    result = tune(net.train(), float(meta["tau"]), cfg, args.out, progress=progress)
    net.eval()
    tau, report = calibrate_tau(net, seed=args.seed + 10_000, pairs=8 if args.short else 48, progress=progress)
    out = Path(args.out)
    torch.save(net.state_dict(), out / WEIGHTS_FILE)
    doc = {**meta, "tau": float(tau), "calibration": report,
           "pose_tuning": {"config": {k: list(v) if isinstance(v, tuple) else v for k, v in vars(cfg).items()},
                           "from_weights": str(args.weights or "shipped"), "tau_during_tuning": float(meta["tau"]),
                           "held_out_before": without_rows(result["before"]), "held_out_after": without_rows(result["after"]),
                           "held_out_change": result["change"]}}
    with open(out / CONFIG_FILE, "w") as f:
        yaml.safe_dump(doc, f, sort_keys=False)
    change = result["change"]
    log.info("wrote %s (tau = %.4f); held-out pose error %.3f -> %.3f deg over %d windows, change %+.1f %% "
             "[%+.1f, %+.1f] (see %s)", out, tau, result["before"]["pose_deg"], result["after"]["pose_deg"],
             result["before"]["windows"], 100 * change["change"], 100 * change["low"], 100 * change["high"], out / LOG)
    return 0

