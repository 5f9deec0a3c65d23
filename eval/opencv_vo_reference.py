"""The classic outside reference on its own: OpenCV two-view VO, frame to frame
(`momentba_plugin.evaluation.reference`; an experiment file runs it beside ours with
``references: [opencv, opencv_gt_scale]``), scored with the project's `momentba_plugin.metrics.rpe`
(delta 1, Sim(3) alignment), as `momentba rpe` does.

    python eval/opencv_vo_reference.py SEQUENCE [SEQUENCE ...] [--max-frames N] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys

from momentba_plugin.evaluation.reference import opencv_vo, with_gt_scale
from momentba_plugin.io import load_sequence
from momentba_plugin.metrics import rpe


def evaluate(path, max_frames=None) -> dict:
    seq = load_sequence(path)
    if seq.groundtruth is None:
        raise SystemExit(f"{path}: no ground truth")
    T_unit, rel, ok = opencv_vo(seq, max_frames)
    n = len(T_unit)
    gt = seq.groundtruth[:n]
    valid = seq.groundtruth_valid[:n]
    out = {"sequence": str(path), "frames": n, "steps_ok": int(ok.sum())}
    # gt-scale needs consecutive ground truth; restrict to the valid stretch
    first = int(valid.argmax())
    rel_v, gt_v = rel[first:n - 1], gt[first:n]
    for name, T in (("sim3", T_unit[first:]), ("gt-scale", with_gt_scale(rel_v, gt_v))):
        m = valid[first:]
        r = rpe(gt_v[m], T[m], delta=1, align="sim3")
        out[name] = {"t_rel": r["t_rel"]["mean"], "r_rel": r["r_rel"]["mean"]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--json", default=None, help="write the results to this file")
    args = ap.parse_args(argv)
    rows = [evaluate(p, args.max_frames) for p in args.sequences]
    print("| sequence | frames | r_rel (deg/frame) | t_rel gt-scale (m/frame) | t_rel sim3 (m/frame) |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['sequence']} | {r['frames']} | {r['gt-scale']['r_rel']:.4f} | {r['gt-scale']['t_rel']:.4f} | "
              f"{r['sim3']['t_rel']:.4f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
