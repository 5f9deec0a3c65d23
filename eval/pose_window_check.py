"""Pose error of pose-tuned weights against their start weights on fresh held-out windows.

    .venv/bin/python eval/pose_window_check.py --weights DIR [--base NAME_OR_DIR] [--config YAML]
                                               [--seed 5000] [--own-tau]

`momentba train pose` chooses nothing on its held-out windows, but comparing several tuning runs
on them does; this script draws a fresh set (the same scenes, `held_out_sequences` renders each,
seeds `--seed` + 1000 + k, never used by the tuning) and evaluates both networks on the same
windows, start poses and prediction errors (`train.pose_tuning.pose_errors`), then prints the change
of the mean pose error with its bootstrap interval (`held_out_change`). The window settings come
from `--config` (a `PoseTuningConfig` YAML, as given to the tuning run). tau: both networks with
the tau the tuning held (the base's; what the tuning's own held-out numbers use), or with
`--own-tau` each with the tau of its YAML (what the VO would run).
"""
from __future__ import annotations

import argparse
import sys

import yaml

from momentba_plugin.frontend.learned import load_network
from momentba_plugin.train.pose_tuning import PoseTuningConfig, held_out_change, held_out_windows, pose_errors


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", required=True, help="the pose-tuned weights folder (momentba train pose --out)")
    ap.add_argument("--base", default=None, help="the start weights (a folder or a shipped name; default: shipped)")
    ap.add_argument("--config", default=None, help="PoseTuningConfig YAML of the tuning run (window, gap, ...)")
    ap.add_argument("--seed", type=int, default=5000, help="seed of the fresh held-out renders")
    ap.add_argument("--own-tau", action="store_true", help="each network with the tau of its YAML")
    args = ap.parse_args(argv)
    fields = {}
    if args.config:
        with open(args.config) as f:
            fields = yaml.safe_load(f) or {}
    cfg = PoseTuningConfig.from_dict({**fields, "seed": args.seed}, args.config or "defaults")
    (base, base_meta), (tuned, tuned_meta) = load_network(args.base), load_network(args.weights)
    tau_base = float(base_meta["tau"])
    tau_tuned = float(tuned_meta["tau"]) if args.own_tau else tau_base
    windows = held_out_windows(cfg)
    before = pose_errors(base, windows, cfg, tau_base, cfg.seed + 2000)
    after = pose_errors(tuned, windows, cfg, tau_tuned, cfg.seed + 2000)
    change = held_out_change(before, after, seed=cfg.seed)
    print(f"fresh held-out windows: {len(windows)} of scenes {', '.join(cfg.held_out)}, window {cfg.window}, "
          f"gap {cfg.gap}, seed {cfg.seed}; tau base {tau_base:.5f}, tuned {tau_tuned:.5f}")
    print("| weights | pose error (deg), mean over windows | rotation (deg) | translation / depth | within 1 px |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, e in (("base", before), ("pose-tuned", after)):
        print(f"| {name} | {e['pose_deg']:.4f} | {e['rot_deg']:.4f} | {e['trans_rel']:.5f} | {e['within1']:.3f} |")
    print(f"change of the mean (renders weigh equally): {100 * change['change']:+.1f} % "
          f"[{100 * change['low']:+.1f}, {100 * change['high']:+.1f}] over {change['sequences']} renders; "
          f"mean per-window change {100 * change['per_window']['change']:+.1f} % "
          f"[{100 * change['per_window']['low']:+.1f}, {100 * change['per_window']['high']:+.1f}]; "
          f"significant: {change['significant']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
