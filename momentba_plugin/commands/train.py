"""`momentba train descriptors --out DIR [--steps N] [--seed S] [--resume] [--short] [--config YAML]`

Trains the learned tracker's network on synthetic pairs (never on the evaluation clips), then
calibrates the softmax temperature tau on held-out synthetic pairs (NEES ~ 2) and writes
DIR/descriptor_net.pt, DIR/descriptor_net.yaml (network, tau, training config) and
DIR/training_log.txt. Copy those three files into momentba_plugin/weights/ to ship them.
"""
from __future__ import annotations

import logging

log = logging.getLogger(__name__)


def add_arguments(parser):
    parser.add_argument("what", choices=["descriptors"], help="what to train")
    parser.add_argument("--out", required=True, help="output folder (checkpoints, weights, config, log)")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (default 3000; 150 with --short)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the network init and of every batch")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.pt")
    parser.add_argument("--short", action="store_true", help="a 1-2 minute run (tests, smoke checks)")
    parser.add_argument("--config", default=None, help="YAML of TrainConfig fields overriding the defaults")


def run(args) -> int:
    import sys

    from momentba_plugin.errors import ConfigError
    from momentba_plugin.train.descriptors import TrainConfig, train, write_config
    from momentba_plugin.yamlfile import read_yaml

    overrides = {}
    if args.config:
        overrides = read_yaml(args.config, "--config training file") or {}
        if not isinstance(overrides, dict):
            raise ConfigError(f"--config {args.config}: expected a mapping of TrainConfig fields")
    if args.short:
        overrides = {"steps": 150, "batch": 4, "points": 64, "checkpoint_every": 50, "log_every": 25,
                     **overrides}
    overrides["seed"] = args.seed
    if args.steps is not None:
        if args.steps < 1:
            raise ConfigError(f"--steps: expected >= 1, got {args.steps}")
        overrides["steps"] = args.steps
    cfg = TrainConfig.from_dict(overrides)
    progress = not args.quiet and sys.stderr.isatty()
    model = train(cfg, args.out, resume=args.resume, progress=progress)
    from momentba_plugin.train.calibrate import calibrate_tau

    pairs = 8 if args.short else 48
    tau, report = calibrate_tau(model.net, seed=cfg.seed + 10_000, pairs=pairs, progress=progress)
    write_config(args.out, cfg, tau, {"calibration": report})
    log.info("wrote %s (tau = %.4f, held-out NEES %.2f)", args.out, tau, report["nees_mean"])
    return 0
