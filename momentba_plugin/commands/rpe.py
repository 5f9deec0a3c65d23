"""`momentba rpe GT EST`: relative pose error (and ATE) between two trajectory files, with the
numbers evo gives (``evo_rpe ... -d DELTA -u f -a -s``, ``evo_ape ... -a -s``).

Files with timestamps (TUM, EuRoC csv) are paired by nearest timestamp within ``--max-diff``
seconds (evo's association); when either file has none (KITTI) the poses are paired by index and
both files must have the same number of poses.
"""
from __future__ import annotations

import logging

FORMATS = ("auto", "tum", "kitti", "euroc")
#: = metrics.ALIGN_MODES, spelled out so that `momentba --help` does not import numpy
ALIGN_CHOICES = ("sim3", "se3", "none")

logger = logging.getLogger(__name__)


def add_arguments(parser):
    parser.add_argument("gt", metavar="GT", help="ground-truth trajectory file (T_wc): TUM, KITTI or EuRoC csv")
    parser.add_argument("est", metavar="EST", help="estimated trajectory file (T_wc): TUM, KITTI or EuRoC csv")
    parser.add_argument("--gt-format", choices=FORMATS, default="auto", help="format of GT (default: detect)")
    parser.add_argument("--est-format", choices=FORMATS, default="auto", help="format of EST (default: detect)")
    parser.add_argument("--delta", type=int, default=1, help="RPE pair distance in frames (default 1)")
    parser.add_argument("--align", choices=ALIGN_CHOICES, default="sim3",
                        help="Umeyama alignment of EST to GT before the metrics (default sim3 = evo -a -s)")
    parser.add_argument("--max-diff", type=float, default=0.01,
                        help="largest timestamp difference (s) when pairing timestamped files (default 0.01)")
    parser.add_argument("--json", action="store_true", help="print the results as one JSON object")


def load_pair(gt_path, est_path, gt_format="auto", est_format="auto", max_diff=0.01):
    """Read both files and pair their poses: returns (gt (N,4,4), est (N,4,4), how they were paired)."""
    from momentba_plugin.errors import DatasetError
    from momentba_plugin.io.trajectory import associate, read_trajectory

    t_gt, T_gt = read_trajectory(gt_path, format=gt_format)
    t_est, T_est = read_trajectory(est_path, format=est_format)
    if t_gt is not None and t_est is not None:
        idx_gt, idx_est = associate(t_gt, t_est, max_diff=max_diff)
        logger.info("associated %d of %d (GT) / %d (EST) poses by timestamp within %g s",
                    len(idx_gt), len(T_gt), len(T_est), max_diff)
        return T_gt[idx_gt], T_est[idx_est], f"by timestamp (max diff {max_diff:g} s)"
    if len(T_gt) != len(T_est):
        raise DatasetError(
            f"{gt_path} has {len(T_gt)} poses and {est_path} has {len(T_est)}: a file without timestamps "
            "(KITTI) is paired by index, so both need the same number of poses")
    return T_gt, T_est, "by index"


def _table(result: dict) -> str:
    keys = ("rmse", "mean", "median", "std", "max")
    rows = [("t_rel (m)", result["t_rel"]), ("r_rel (deg)", result["r_rel"]),
            ("r_rel (rad)", result["r_rel_rad"]), ("ATE (m)", result["ate"])]
    lines = [f"{'':12s}" + "".join(f"{k:>12s}" for k in keys)]
    lines += [f"{name:12s}" + "".join(f"{stats[k]:12.6g}" for k in keys) for name, stats in rows]
    return "\n".join(lines)


def run(args) -> int:
    import json

    from momentba_plugin.metrics import ate, rpe

    gt, est, paired = load_pair(args.gt, args.est, args.gt_format, args.est_format, args.max_diff)
    result = rpe(gt, est, delta=args.delta, align=args.align)
    result["ate"] = {k: v for k, v in ate(gt, est, align=args.align).items() if k not in ("scale", "poses")}
    result.update(align=args.align, delta=args.delta, poses=int(len(gt)))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{len(gt)} poses paired {paired}; {result['pairs']} pairs at delta {args.delta} frame(s); "
          f"alignment {args.align}, scale {result['scale']:.6g}")
    print(_table(result))
    return 0
