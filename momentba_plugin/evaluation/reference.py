"""The classic outside reference: OpenCV two-view VO, frame to frame (Shi-Tomasi corners, pyramidal
Lucas-Kanade, 5-point essential matrix with RANSAC, recoverPose), on the same sequences as ours.

Its translation has no scale; two ways of completing it (`VARIANTS`): ``unit-steps`` (unit steps, the
whole trajectory Sim(3)-aligned by the metric like ours) and ``gt-scale`` (each step's length taken
from the ground truth, as the popular tutorials do). `run_reference` writes a run folder like
`momentba run` (trajectory.txt TUM `T_wc`, run.json with frame_indices), so both are scored by the
same `evaluate_run`.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from momentba_plugin.geometry.lie import make_pose, se3_inverse
from momentba_plugin.io.trajectory import TrajectoryWriter

VARIANTS = ("unit-steps", "gt-scale")


def _grey(img):
    import cv2

    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def _detect(grey, n=2000):
    import cv2

    pts = cv2.goodFeaturesToTrack(grey, maxCorners=n, qualityLevel=0.01, minDistance=7, blockSize=7)
    return np.zeros((0, 1, 2), np.float32) if pts is None else pts.astype(np.float32)


def opencv_vo(sequence, max_frames=None, min_features=1500):
    """(T_wc (N, 4, 4) with unit steps, relative motions (N-1, 4, 4) camera k -> k+1 (unit
    translation), per-step success flags). Images are undistorted with the camera's model first.
    Deterministic: OpenCV's RANSAC seeds its own generator on every call."""
    import cv2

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


def reference_trajectory(sequence, variant: str, max_frames=None):
    """(T_wc (M, 4, 4), frame indices (M,), steps solved) of the reference `variant`. gt-scale needs
    consecutive ground truth, so it starts at the first frame with a ground-truth pose."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown reference variant {variant!r}; known: {', '.join(VARIANTS)}")
    T_unit, rel, ok = opencv_vo(sequence, max_frames)
    n = len(T_unit)
    if variant == "unit-steps":
        return T_unit, np.arange(n), int(ok.sum())
    if sequence.groundtruth is None:
        return np.zeros((0, 4, 4)), np.zeros(0, int), int(ok.sum())
    first = int(np.argmax(sequence.groundtruth_valid[:n]))
    return with_gt_scale(rel[first:n - 1], sequence.groundtruth[first:n]), np.arange(first, n), int(ok.sum())


def run_reference(sequence, out, variant: str, *, max_frames=None, settings=None) -> dict:
    """Run the reference over `sequence` into folder `out` (trajectory.txt, run.json with status,
    frames_total / tracked, frame_indices, fps, settings); returns run.json's content."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    T_wc, idx, steps_ok = reference_trajectory(sequence, variant, max_frames)
    wall = time.perf_counter() - t0
    with TrajectoryWriter(out / "trajectory.txt") as traj:
        for i, T in zip(idx, T_wc):
            traj.write(float(sequence.timestamps[i]), T)
    total = len(sequence) if max_frames is None else min(len(sequence), max_frames)
    data = {"status": "finished", "settings": dict(settings or {}), "frames_total": total,
            "frames_tracked": len(idx), "frames_lost": total - len(idx), "steps_solved": steps_ok,
            "frame_indices": [int(i) for i in idx], "fps": total / wall if wall > 0 else float("nan"),
            "timings_s": {"total_wall": round(wall, 4)}}
    tmp = out / "run.json.tmp"
    tmp.write_text(json.dumps(data, indent=1, default=float))
    os.replace(tmp, out / "run.json")
    return data
