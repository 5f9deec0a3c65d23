"""The shared-clips table (docs/results.md): `momentba run` on the shared clips and a synthetic sequence, for each
front-end and covariance mode, scored with the project's RPE (delta 1, Sim(3)); the OpenCV
two-view reference (`momentba_plugin.evaluation.reference`, GT step length) as a row beside them.
A command-line front for `momentba_plugin.evaluation` (what `momentba eval` runs;
eval/experiments/shared_clips.yaml is the same experiment as a file).

    python eval/run_clips.py [--clips kitti tartanair euroc synthetic] [--frontends ncc orb learned]
                             [--covs constant isotropic anisotropic] [--config eval/configs/default.yaml]
                             [--out eval_out] [--workers N] [--force] [--no-reference]

Each run's outputs stay in OUT/<clip>/<frontend>_<cov>/ (trajectory.txt, keyframes.txt, run.json);
OUT/results.{md,tex,csv,json} hold the tables (the reference's run folders are OUT/<clip>/opencv_gt-scale/).
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from momentba_plugin.evaluation.experiment import experiment_from_dict
from momentba_plugin.evaluation.pipeline import run_experiment
from momentba_plugin.evaluation.results import markdown_document, write_results

DATA = Path(os.environ.get("MOMENTBA_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data")).resolve()
#: clip -> (sequence path, table name)
CLIPS = {
    "kitti": (DATA / "kitti_odometry", "KITTI S1"),
    "tartanair": (DATA / "tartanair_hospital_P000", "TartanAir P000"),
    "euroc": (DATA / "euroc_V1_01_micro", "EuRoC V1_01 micro"),
    "synthetic": ("synthetic:hospital:150:1", "synthetic hospital 150"),
}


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
                                "references": [] if args.no_reference else ["opencv_gt_scale"],
                                "vo_config": args.config}, "eval/run_clips.py")
    rows = run_experiment(exp, args.out, workers=args.workers, force=args.force)
    _, tables = write_results(rows, exp, args.out)
    print(markdown_document(tables))
    return 0


if __name__ == "__main__":
    from momentba_plugin.errors import MomentBAError

    try:
        sys.exit(main())
    except MomentBAError as exc:
        sys.exit(f"eval/run_clips.py: error: {exc}")
