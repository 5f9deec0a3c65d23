"""The README results table: `momentba run` on the shared clips and a synthetic sequence, for each
front-end and covariance mode, scored with the project's RPE (delta 1, Sim(3)); the OpenCV
two-view reference (eval/opencv_vo_reference.py) beside it. A command-line front for
`momentba_plugin.vo.experiment` (what `momentba eval` runs; eval/experiments/shared_clips.yaml is
the same experiment as a file).

    python eval/run_clips.py [--clips kitti tartanair euroc synthetic] [--frontends ncc orb learned]
                             [--covs constant isotropic anisotropic] [--config eval/configs/default.yaml]
                             [--out eval_out] [--workers N] [--force] [--no-reference]

Each run's outputs stay in OUT/<clip>/<frontend>_<cov>/ (trajectory.txt, keyframes.txt, run.json);
OUT/results.json and OUT/results.md hold the table, OUT/reference.json the OpenCV reference.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from momentba_plugin.vo.experiment import experiment_from_dict, run_experiment, write_results

DATA = Path(os.environ.get("MOMENTBA_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data")).resolve()
#: clip -> (sequence path, table name)
CLIPS = {
    "kitti": (DATA / "kitti_odometry", "KITTI S1"),
    "tartanair": (DATA / "tartanair_hospital_P000", "TartanAir P000"),
    "euroc": (DATA / "euroc_V1_01_micro", "EuRoC V1_01 micro"),
    "synthetic": ("synthetic:hospital:150:1", "synthetic hospital 150"),
}


def reference_rows(clips) -> list:
    """OpenCV two-view reference (gt scale per step) on the real clips: r_rel deg/frame, t_rel m/frame."""
    sys.path.insert(0, str(Path(__file__).parent))
    from opencv_vo_reference import evaluate as reference

    rows = []
    for clip in clips:
        if clip == "synthetic":
            continue
        ref = reference(CLIPS[clip][0])
        rows.append({"sequence": CLIPS[clip][1], "frames": ref["frames"], "r_rel": ref["gt-scale"]["r_rel"],
                     "t_rel": ref["gt-scale"]["t_rel"]})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", nargs="+", default=list(CLIPS), choices=list(CLIPS))
    ap.add_argument("--frontends", nargs="+", default=["ncc", "orb"])
    ap.add_argument("--covs", nargs="+", default=["constant", "isotropic", "anisotropic"])
    ap.add_argument("--config", default=None, help="VO config YAML (default: built-in defaults)")
    ap.add_argument("--out", default="eval_out")
    ap.add_argument("--workers", type=int, default=1, help="runs in N processes (default 1)")
    ap.add_argument("--force", action="store_true", help="re-run finished run folders too")
    ap.add_argument("--no-reference", action="store_true", help="skip the OpenCV reference")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    exp = experiment_from_dict({"sequences": [{"path": str(CLIPS[c][0]), "name": CLIPS[c][1]} for c in args.clips],
                                "frontends": args.frontends, "covariances": args.covs,
                                "vo_config": args.config}, "eval/run_clips.py")
    rows = run_experiment(exp, args.out, workers=args.workers, force=args.force)
    print(write_results(rows, args.out, source="eval/run_clips.py " + " ".join(argv or sys.argv[1:])))
    if not args.no_reference:
        ref = reference_rows(args.clips)
        for r in ref:
            print(f"OpenCV two-view reference, {r['sequence']}: r_rel {r['r_rel']:.4f} deg/frame, "
                  f"t_rel {r['t_rel']:.5f} m/frame ({r['frames']} frames)")
        (Path(args.out) / "reference.json").write_text(json.dumps(ref, indent=1, default=float))
    return 0


if __name__ == "__main__":
    from momentba_plugin.errors import MomentBAError

    try:
        sys.exit(main())
    except MomentBAError as exc:
        sys.exit(f"eval/run_clips.py: error: {exc}")
