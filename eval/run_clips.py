"""The README results table: `momentba run` on the shared clips and a synthetic sequence, for each
front-end and covariance mode, scored with the project's RPE (delta 1, Sim(3)), with frames tracked
and fps; the OpenCV two-view reference (eval/opencv_vo_reference.py) beside it.

    python eval/run_clips.py [--clips kitti tartanair euroc synthetic] [--frontends ncc orb learned]
                             [--covs constant isotropic anisotropic] [--config eval/configs/default.yaml]
                             [--out eval_out] [--no-reference]

Each run's outputs stay in OUT/<clip>/<frontend>-<cov>/ (trajectory.txt, keyframes.txt, run.json);
OUT/results.json and OUT/results.md hold the table.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from momentba_plugin.io import load_sequence
from momentba_plugin.vo.config import VOConfig, load_config
from momentba_plugin.vo.evaluation import evaluate_run
from momentba_plugin.vo.runner import run_sequence

DATA = Path(os.environ.get("MOMENTBA_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data")).resolve()
CLIPS = {
    "kitti": DATA / "kitti_odometry",
    "tartanair": DATA / "tartanair_hospital_P000",
    "euroc": DATA / "euroc_V1_01_micro",
    "synthetic": "synthetic:hospital:150:1",
}


def _fmt(v, spec):
    return "n/a" if v is None else format(v, spec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", nargs="+", default=list(CLIPS), choices=list(CLIPS))
    ap.add_argument("--frontends", nargs="+", default=["ncc", "orb"])
    ap.add_argument("--covs", nargs="+", default=["constant", "isotropic", "anisotropic"])
    ap.add_argument("--config", default=None, help="VO config YAML (default: built-in defaults)")
    ap.add_argument("--out", default="eval_out")
    ap.add_argument("--no-reference", action="store_true", help="skip the OpenCV reference")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    base = load_config(args.config) if args.config else VOConfig()
    out = Path(args.out)
    rows = []
    for clip in args.clips:
        seq = load_sequence(CLIPS[clip])
        for fe in args.frontends:
            # ORB's covariance model is fixed; one run is enough
            for cov in (args.covs if fe != "orb" else args.covs[:1]):
                run_dir = out / clip / f"{fe}-{cov}"
                cfg = base.with_frontend(fe, cov)
                run_sequence(seq, run_dir, cfg, quiet=True, settings={"sequence": str(CLIPS[clip]),
                                                                      "frontend": fe, "covariance": cov})
                r = evaluate_run(seq, run_dir)
                rows.append({"clip": clip, "frontend": fe, "covariance": cov if fe != "orb" else "orb", **r})
                print(f"{clip:10s} {fe:8s} {rows[-1]['covariance']:12s} tracked {r['frames_tracked']}/"
                      f"{r['frames_total']}  r_rel {_fmt(r['r_rel'], '.4f')}  t_rel {_fmt(r['t_rel'], '.5f')}  "
                      f"fps {_fmt(r['fps'], '.1f')}", flush=True)
        if not args.no_reference and clip != "synthetic":
            sys.path.insert(0, str(Path(__file__).parent))
            from opencv_vo_reference import evaluate as reference

            ref = reference(CLIPS[clip])
            rows.append({"clip": clip, "frontend": "opencv-2view", "covariance": "-", "frames_tracked": ref["frames"],
                         "frames_total": ref["frames"], "r_rel": ref["gt-scale"]["r_rel"],
                         "t_rel": ref["gt-scale"]["t_rel"], "fps": None, "ate": None})
    lines = ["| clip | front-end | covariance | frames tracked | r_rel (deg/frame) | t_rel (m/frame) | fps |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['clip']} | {r['frontend']} | {r['covariance']} | {r['frames_tracked']}/{r['frames_total']} | "
                     f"{_fmt(r['r_rel'], '.4f')} | {_fmt(r['t_rel'], '.5f')} | {_fmt(r['fps'], '.1f')} |")
    table = "\n".join(lines)
    print("\n" + table)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(table + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
