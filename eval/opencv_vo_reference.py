"""The classic outside reference: OpenCV two-view VO, frame to frame (Shi-Tomasi corners, pyramidal
Lucas-Kanade, 5-point essential matrix with RANSAC, recoverPose), on the same sequences as ours.

Its translation has no scale; two ways of completing it are reported: ``gt-scale`` (each step's
length taken from the ground truth, as the popular tutorials do) and ``sim3`` (unit steps, the
whole trajectory Sim(3)-aligned by the metric like ours). Both are scored with the project's
`momentba_plugin.metrics.rpe` (delta 1, Sim(3) alignment), as `momentba rpe` does.

    python eval/opencv_vo_reference.py SEQUENCE [SEQUENCE ...] [--max-frames N] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys

import cv2
import numpy as np

from momentba_plugin.geometry.lie import make_pose, se3_inverse
from momentba_plugin.io import load_sequence
from momentba_plugin.metrics import rpe


def _grey(img):
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def _detect(grey, n=2000):
    pts = cv2.goodFeaturesToTrack(grey, maxCorners=n, qualityLevel=0.01, minDistance=7, blockSize=7)
    return np.zeros((0, 1, 2), np.float32) if pts is None else pts.astype(np.float32)


def opencv_vo(sequence, max_frames=None, min_features=1500):
    """(T_wc (N, 4, 4) with unit steps, relative motions (N-1, 4, 4) camera k -> k+1 (unit
    translation), per-step success flags). Images are undistorted with the camera's model first."""
    cam = sequence.camera
    K = cam.K
    n = len(sequence) if max_frames is None else min(len(sequence), max_frames)
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    prev = _grey(sequence[0].image)
    p0 = _detect(prev)
    rel, ok_steps = [], []
    for i in range(1, n):
        cur = _grey(sequence[i].image)
        if len(p0) < 8:
            p0 = _detect(prev)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **lk)
        good = st.ravel() == 1
        a, b = p0[good].reshape(-1, 2).astype(np.float64), p1[good].reshape(-1, 2).astype(np.float64)
        if cam.is_distorted and len(a):
            a, b = cam.undistort_points(a), cam.undistort_points(b)
        T = np.eye(4)
        ok = False
        if len(a) >= 8:
            E, mask = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
            if E is not None and E.shape == (3, 3):
                _, R, t, _ = cv2.recoverPose(E, a, b, K, mask=mask)
                T = make_pose(R, t.ravel())  # T_{k+1, k}: camera k -> camera k+1
                ok = True
        rel.append(T)
        ok_steps.append(ok)
        p0 = p1[good].reshape(-1, 1, 2)
        if len(p0) < min_features:
            p0 = _detect(cur)
        prev = cur
    T_wc = [np.eye(4)]
    for T in rel:
        T_wc.append(T_wc[-1] @ se3_inverse(T))
    return np.stack(T_wc), np.stack(rel) if rel else np.zeros((0, 4, 4)), np.array(ok_steps)


def with_gt_scale(rel, gt):
    """T_wc chained from the relative motions with each step's length from the ground truth."""
    T_wc = [np.eye(4)]
    for k, T in enumerate(rel):
        step = np.linalg.norm(gt[k + 1, :3, 3] - gt[k, :3, 3])
        S = T.copy()
        norm = np.linalg.norm(S[:3, 3])
        S[:3, 3] = S[:3, 3] / norm * step if norm > 0 else 0.0
        T_wc.append(T_wc[-1] @ se3_inverse(S))
    return np.stack(T_wc)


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
    first = int(np.argmax(valid))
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
