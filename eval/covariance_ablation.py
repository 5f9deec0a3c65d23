"""Covariance-mode ablation in the VO host: constant / isotropic / anisotropic (and structure)
on several synthetic scenes and seeds, with the tracker's eigenvalue floor `eig_min` (px²) as
the second factor. Prints mean r_rel (deg/frame) and t_rel (m/frame), Sim(3), delta 1, per cell
and the anisotropic / constant ratio of r_rel averaged over the runs.

    python eval/covariance_ablation.py --scenes hospital room corridor --seeds 0 1 \
        --eig-min 0.01 0.25 1.0 --frames 60 --out runs/ablation
"""
from __future__ import annotations

import argparse
import json
import logging
import tempfile
from pathlib import Path

import numpy as np

from momentba_plugin.commands.demo import rendered_sequence
from momentba_plugin.vo.config import config_from_dict
from momentba_plugin.vo.evaluation import evaluate_run
from momentba_plugin.vo.runner import run_sequence


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["hospital", "room", "corridor"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--features", type=int, default=300)
    ap.add_argument("--frontend", default="ncc", choices=("ncc", "learned"))
    ap.add_argument("--modes", nargs="+", default=["constant", "isotropic", "anisotropic"])
    ap.add_argument("--eig-min", nargs="+", type=float, default=[0.01, 0.25, 1.0],
                    help="tracker eigenvalue floors to compare (px²)")
    ap.add_argument("--out", default=None, help="folder for the runs and results.json (default: a temp folder)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    out = Path(args.out or tempfile.mkdtemp(prefix="momentba_ablation_"))
    results = []
    for scene in args.scenes:
        for seed in args.seeds:
            seq = rendered_sequence(scene, args.frames, seed, quiet=True)
            for eig_min in args.eig_min:
                for mode in args.modes:
                    cfg = config_from_dict({"frontend": {"kind": args.frontend, "covariance": mode,
                                                         "num_features": args.features,
                                                         "options": {"eig_min": eig_min}}})
                    run_dir = out / f"{scene}_{seed}_{eig_min:g}_{mode}"
                    run_sequence(seq, run_dir, cfg, quiet=True)
                    r = evaluate_run(seq, run_dir)
                    results.append(dict(scene=scene, seed=seed, eig_min=eig_min, mode=mode, **r))
                    print(f"{scene:9s} seed {seed} eig_min {eig_min:<5g} {mode:12s} tracked "
                          f"{r['frames_tracked']}/{r['frames_total']} r_rel {r['r_rel'] or float('nan'):.4f} "
                          f"t_rel {r['t_rel'] or float('nan'):.5f}", flush=True)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=float))

    # means over the (scene, seed, eig_min) cells that every mode scored, so the modes are compared
    # on the same sequences (a mode that did not initialise on a sequence would drop it from its mean)
    scored = {}
    for r in results:
        scored.setdefault((r["scene"], r["seed"], r["eig_min"]), []).append(r["r_rel"] is not None)
    complete = {cell for cell, ok in scored.items() if len(ok) == len(args.modes) and all(ok)}

    def mean_of(key, **match):
        vals = [r[key] for r in results if all(r[k] == v for k, v in match.items())
                and (r["scene"], r["seed"], r["eig_min"]) in complete]
        return float(np.mean(vals)) if vals else float("nan")

    left_out = sorted(f"{c[0]} seed {c[1]} eig_min {c[2]:g}" for c in set(scored) - complete)
    print(f"\nmean over {len(args.scenes)} scenes x {len(args.seeds)} seeds, front-end {args.frontend}; "
          "r_rel deg/frame (t_rel m/frame)" + (f"; left out (not scored in every mode): {', '.join(left_out)}"
                                               if left_out else "") + "\n")
    print("| eig_min (px²) | " + " | ".join(args.modes) + " | aniso / constant r_rel |")
    print("|---" * (len(args.modes) + 2) + "|")
    for eig_min in args.eig_min:
        cells = [f"{mean_of('r_rel', eig_min=eig_min, mode=m):.4f} ({mean_of('t_rel', eig_min=eig_min, mode=m):.5f})"
                 for m in args.modes]
        ratio = mean_of("r_rel", eig_min=eig_min, mode="anisotropic") / mean_of("r_rel", eig_min=eig_min, mode="constant")
        print(f"| {eig_min:g} | " + " | ".join(cells) + f" | {ratio:.2f} |")
    print(f"\nruns and results.json in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
