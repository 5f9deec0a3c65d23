"""Covariance ranking and coverage against the true epipolar geometry, on any sequence with
ground-truth poses (a KITTI, TartanAir, EuRoC or TUM folder, or synthetic:SCENE:N:SEED).

    .venv/bin/python eval/epipolar_calibration.py SEQUENCE [SEQUENCE ...] [--trackers learned ncc]
        [--pairs 40] [--gap 1] [--features 1000] [--coarse-ambiguity K] [--json OUT]

Pairs: `--pairs` frames k spread evenly over the sequence with k + gap, both with a ground-truth pose
and a baseline of at least 1e-6 (pose units). Each tracker detects its own keypoints in frame k and
tracks them into k + gap with no prediction (search centre = the keypoint), as between consecutive
frames. For every valid track, with F from the true relative pose and the camera's K (keypoint and
match undistorted first, the covariance mapped through the undistortion's Jacobian):
- d: the signed distance (px) of the match to the epipolar line of its keypoint, and n the line's
  unit normal; sigma = sqrt(n^T Sigma n) px, the covariance's prediction of |d|;
- in 95 %: the share with |d| <= 1.96 sigma (target 0.95);
- DAC Spearman: 10 equal-count bins by sigma, predicted sigma (root mean sigma^2) against the RMS of d,
  their rank correlation; over all valid tracks and over those with |d| <= 3 px.
d sees only the error across the line: a match that slid along its epipolar line is not counted.
Prints a Markdown table per sequence; --json writes every number.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import covariance_quality as cq  # noqa: E402
from momentba_plugin.errors import ConfigError, DatasetError  # noqa: E402
from momentba_plugin.frontend.tracker import SimilarityTracker  # noqa: E402
from momentba_plugin.geometry.lie import hat  # noqa: E402
from momentba_plugin.io import load_sequence  # noqa: E402

INLIER_PX = 3.0
Z95 = 1.959964  #: two-sided 95 % of a 1-D Gaussian


def fundamental(K: np.ndarray, T_wc1: np.ndarray, T_wc2: np.ndarray) -> np.ndarray:
    """F (3x3) with x2^T F x1 = 0 for undistorted pixels x1 of camera 1 and x2 of camera 2 (T_wc: camera
    to world, 4x4)."""
    T_21 = np.linalg.inv(T_wc2) @ T_wc1  # camera 1 -> camera 2
    E = hat(T_21[:3, 3]) @ T_21[:3, :3]
    Kinv = np.linalg.inv(K)
    return Kinv.T @ E @ Kinv


def epipolar_residuals(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d (N,) px, n (N, 2)): signed distance of x2 (N, 2) to the epipolar line F x1 and the line's unit
    normal (d = n . (x2 - p) for any point p of the line)."""
    line = np.c_[x1, np.ones(len(x1))] @ F.T  # (N, 3): a u + b v + c = 0 in image 2
    norm = np.hypot(line[:, 0], line[:, 1])
    d = (line[:, 0] * x2[:, 0] + line[:, 1] * x2[:, 1] + line[:, 2]) / norm
    return d, line[:, :2] / norm[:, None]


def dac_spearman(sigma: np.ndarray, d: np.ndarray, bins: int = 10) -> float:
    """`covariance_quality.dac_check`'s rank correlation (equal-count bins by sigma^2, predicted root
    mean sigma^2 against RMS d); NaN with fewer than two tracks per bin."""
    return cq.dac_check(sigma ** 2, d, bins)[2] if len(sigma) >= 2 * bins else float("nan")


def pair_indices(sequence, pairs: int, gap: int) -> list[int]:
    """Up to `pairs` frames k (evenly spread) whose k and k + gap have ground truth and a baseline."""
    gt, ok = sequence.groundtruth, sequence.groundtruth_valid
    candidates = [k for k in range(len(sequence) - gap) if ok[k] and ok[k + gap]
                  and np.linalg.norm(gt[k][:3, 3] - gt[k + gap][:3, 3]) > 1e-6]
    if not candidates:
        raise DatasetError(f"{sequence.name}: no frame pair {gap} apart with ground-truth poses and a baseline")
    pick = np.linspace(0, len(candidates) - 1, min(pairs, len(candidates))).round().astype(int)
    return [candidates[i] for i in np.unique(pick)]


def sequence_tracks(tracker: SimilarityTracker, sequence, ks: list[int], gap: int) -> dict:
    """d (M,), sigma (M,) and the valid flags (over all tracked keypoints) of every pair (k, k + gap)."""
    cam, gt = sequence.camera, sequence.groundtruth
    K = cam.K
    d_all, s_all, valid_all = [], [], []
    for k in ks:
        a, b = sequence[k].image, sequence[k + gap].image
        kps = tracker.detect(a)
        res = tracker.track(a, b, kps)
        valid_all.append(res.valid)
        x1, x2, cov = kps[res.valid], res.kps[res.valid], res.cov[res.valid]
        if cam.is_distorted:
            J = cam.undistortion_jacobian(x2)
            cov = J @ cov @ J.transpose(0, 2, 1)
            x1, x2 = cam.undistort_points(x1), cam.undistort_points(x2)
        d, n = epipolar_residuals(fundamental(K, gt[k], gt[k + gap]), x1, x2)
        d_all.append(d)
        s_all.append(np.sqrt(np.einsum("ni,nij,nj->n", n, cov, n)))
    return {"d": np.concatenate(d_all), "sigma": np.concatenate(s_all), "valid": np.concatenate(valid_all)}


def summarise(tracks: dict) -> dict:
    d, sigma, valid = tracks["d"], tracks["sigma"], tracks["valid"]
    inl = np.abs(d) <= INLIER_PX
    return {"tracks": int(len(valid)), "valid": int(valid.sum()), "valid_fraction": float(valid.mean()),
            "within_3px": float(inl.mean()), "median_abs_d_px": float(np.median(np.abs(d))),
            "in95": float(np.mean(np.abs(d) <= Z95 * sigma)),
            "in95_within_3px": float(np.mean(np.abs(d[inl]) <= Z95 * sigma[inl])),
            "dac_spearman": dac_spearman(sigma, d), "dac_spearman_within_3px": dac_spearman(sigma[inl], d[inl])}


COLUMNS = [("valid", "valid_fraction"), ("|d| <= 3 px", "within_3px"), ("median |d| px", "median_abs_d_px"),
           ("in 95 %", "in95"), ("in 95 %, <= 3 px", "in95_within_3px"), ("DAC Spearman", "dac_spearman"),
           ("DAC Spearman, <= 3 px", "dac_spearman_within_3px")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequences", nargs="+", help="dataset folders or synthetic:SCENE:N:SEED, with ground truth")
    ap.add_argument("--trackers", nargs="+", default=["learned", "ncc"], choices=["learned", "ncc"])
    ap.add_argument("--pairs", type=int, default=40, help="frame pairs per sequence, spread evenly")
    ap.add_argument("--gap", type=int, default=1, help="frames between the two images of a pair")
    ap.add_argument("--features", type=int, default=1000, help="keypoints per first image")
    ap.add_argument("--coarse-ambiguity", type=float, default=None,
                    help="TrackerOptions.coarse_ambiguity for every tracker (default: the tracker's, 0: off)")
    ap.add_argument("--json", default=None, help="write the report as JSON here")
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.gap < 1 or args.features < 1:
        raise ConfigError(f"--pairs, --gap and --features must be >= 1, got {args.pairs}, {args.gap}, {args.features}")
    options = {} if args.coarse_ambiguity is None else {"coarse_ambiguity": args.coarse_ambiguity}
    trackers = {name: SimilarityTracker(name, num_features=args.features, **options) for name in args.trackers}
    report = {}
    for path in args.sequences:
        sequence = load_sequence(path)
        if sequence.groundtruth is None:
            raise DatasetError(f"{path}: no ground-truth poses")
        ks = pair_indices(sequence, args.pairs, args.gap)
        rows = {name: summarise(sequence_tracks(t, sequence, ks, args.gap)) for name, t in trackers.items()}
        report[path] = {"pairs": [[k, k + args.gap] for k in ks], "trackers": rows}
        print(f"\n### {sequence.name}: {len(ks)} pairs {args.gap} frame(s) apart, epipolar truth"
              + "".join(f", {k} {v:g}" for k, v in options.items()) + "\n")
        print("| tracker | tracks | " + " | ".join(c for c, _ in COLUMNS) + " |")
        print("|" + " --- |" * (2 + len(COLUMNS)))
        for name, r in rows.items():
            print(f"| {name} | {r['tracks']} | " + " | ".join(f"{r[k]:.3f}" for _, k in COLUMNS) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
