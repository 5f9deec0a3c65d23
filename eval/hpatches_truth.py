"""How exact is HPatches' homography truth at the sub-pixel level the covariances work at?

    .venv/bin/python eval/hpatches_truth.py [--folder ../shared/data/hpatches_v_graffiti] [--targets 2 3]

1. Residual field of the given homography H_1_k: image 1 is warped by H into image k's frame (so a
   template has no viewpoint distortion left if H is exact), and 15x15 templates at Shi-Tomasi corners of
   the warped image are located in image k by NCC (cv2.matchTemplate, +-4 px, parabolic sub-pixel peak,
   score > 0.8). Printed: median / 90 % of |residual| (px), the correlation of each residual component
   with that of the nearest other corner (matching noise is independent between corners; an error of
   the truth is smooth), and the residual left on a held-out half of the corners after a polynomial
   correction field of degree 0 (a shift) or 3 fitted (Huber-weighted least squares) on the other half.
2. The covariance report's HPatches rows (`covariance_quality.hpatches_samples`, anisotropic, tau
   fitted on the synthetic training scenes) with the file's truth and with the truth moved by the
   degree-3 field fitted on all corners: how much of the graffiti coverage gap the truth explains.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import covariance_quality as cq  # noqa: E402
from momentba_plugin.frontend.image import to_grey_float32  # noqa: E402
from momentba_plugin.io.images import read_unchanged  # noqa: E402

HALF_TEMPLATE, SEARCH = 7, 4  # px
MIN_SCORE = 0.8
FIELD_DEGREE = 3


def grey(path: Path) -> np.ndarray:
    """Grey float32 0..255 of an image file, as the trackers convert it (DatasetError when unreadable)."""
    return 255.0 * to_grey_float32(read_unchanged(path), str(path))


def residual_field(img1: np.ndarray, imgk: np.ndarray, H: np.ndarray, corners: int = 1200):
    """(points (M, 2) px in image k, residuals (M, 2) px): where a template of image 1 warped by H lies in
    image k, relative to where H puts it."""
    warped = cv2.warpPerspective(img1, H, (imgk.shape[1], imgk.shape[0]), flags=cv2.INTER_LINEAR)
    footprint = cv2.warpPerspective(np.ones_like(img1), H, (imgk.shape[1], imgk.shape[0])) > 0.999
    pts = cv2.goodFeaturesToTrack(warped.astype(np.uint8), corners, 0.005, 6).reshape(-1, 2)
    r, s = HALF_TEMPLATE, SEARCH
    points, residuals = [], []
    for x, y in np.rint(pts).astype(int):
        y0, y1, x0, x1 = y - r - s, y + r + s + 1, x - r - s, x + r + s + 1
        if y0 < 0 or x0 < 0 or y1 > imgk.shape[0] or x1 > imgk.shape[1] or not footprint[y0:y1, x0:x1].all():
            continue
        score = cv2.matchTemplate(imgk[y0:y1, x0:x1], warped[y - r:y + r + 1, x - r:x + r + 1], cv2.TM_CCOEFF_NORMED)
        iy, ix = np.unravel_index(score.argmax(), score.shape)
        if score[iy, ix] <= MIN_SCORE or not (0 < ix < 2 * s and 0 < iy < 2 * s):
            continue
        dx = (score[iy, ix + 1] - score[iy, ix - 1]) / (2 * (2 * score[iy, ix] - score[iy, ix + 1] - score[iy, ix - 1]))
        dy = (score[iy + 1, ix] - score[iy - 1, ix]) / (2 * (2 * score[iy, ix] - score[iy + 1, ix] - score[iy - 1, ix]))
        points.append((x, y))
        residuals.append((ix - s + dx, iy - s + dy))
    return np.asarray(points, float), np.asarray(residuals, float)


def field_basis(points: np.ndarray, degree: int, shape) -> np.ndarray:
    """Monomials x^i y^j, i + j <= degree, of the coordinates scaled to [-1, 1] over an image of `shape`."""
    x = points[:, 0] / (shape[1] / 2) - 1
    y = points[:, 1] / (shape[0] / 2) - 1
    return np.stack([x ** i * y ** j for i in range(degree + 1) for j in range(degree + 1 - i)], axis=1)


def fit_field(points, residuals, degree: int, shape, huber_px: float = 1.0, rounds: int = 10) -> np.ndarray:
    """Coefficients (terms, 2) of the correction field, by iteratively reweighted least squares (Huber)."""
    A = field_basis(points, degree, shape)
    w = np.ones(len(points))
    for _ in range(rounds):
        coef = np.linalg.lstsq(A * w[:, None], residuals * w[:, None], rcond=None)[0]
        r = np.linalg.norm(A @ coef - residuals, axis=1)
        w = np.sqrt(np.minimum(1.0, huber_px / np.maximum(r, 1e-9)))
    return coef


def truth_report(points, residuals, shape, seed: int = 0) -> dict:
    norm = np.linalg.norm(residuals, axis=1)
    _, nearest = cKDTree(points).query(points, k=2)
    other = residuals[nearest[:, 1]]
    out = {"n": len(points), "median": float(np.median(norm)), "q90": float(np.quantile(norm, 0.9)),
           "nn_corr": [float(np.corrcoef(residuals[:, a], other[:, a])[0, 1]) for a in (0, 1)]}
    half = np.random.default_rng(seed).random(len(points)) < 0.5
    for degree in (0, FIELD_DEGREE):
        coef = fit_field(points[half], residuals[half], degree, shape)
        left = np.linalg.norm(residuals[~half] - field_basis(points[~half], degree, shape) @ coef, axis=1)
        out[f"held_out_deg{degree}"] = float(np.median(left))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path, default=cq.DATA / "hpatches_v_graffiti")
    ap.add_argument("--targets", type=int, nargs="+", default=[2, 3])
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    img1 = grey(args.folder / "1.ppm")
    fields = {}
    print("| pair | corners | median residual (px) | 90 % (px) | nearest-corner correlation x / y | "
          f"held out after a shift | held out after the degree-{FIELD_DEGREE} field |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for k in args.targets:
        imgk = grey(args.folder / f"{k}.ppm")
        H = cq.load_homography(args.folder, k)
        points, residuals = residual_field(img1, imgk, H)
        rep = truth_report(points, residuals, imgk.shape)
        fields[k] = (H, fit_field(points, residuals, FIELD_DEGREE, imgk.shape), imgk.shape)
        print(f"| 1→{k} | {rep['n']} | {rep['median']:.2f} | {rep['q90']:.2f} | {rep['nn_corr'][0]:.2f} / "
              f"{rep['nn_corr'][1]:.2f} | {rep['held_out_deg0']:.2f} | {rep[f'held_out_deg{FIELD_DEGREE}']:.2f} |")
    print("\n| tracker (tau) | pair | truth | n | NEES median | inside 95 % ellipse | DAC Spearman | "
          "DAC Spearman, errors <= 3 px |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for kind in ("ncc", "learned"):
        tracker = cq.SimilarityTracker(kind, num_features=400)
        train = cq.synthetic_samples(tracker, cq.TRAIN, 6)
        fit, _ = cq.fit_population(train, lambda t: replace(tracker.covariance, tau=t), "valid", cq.INLIER_PX,
                                   cq.match_errors(train, cq.sample_peaks(train)))
        model = replace(tracker.covariance, tau=fit.tau)
        for k, (H, coef, shape) in fields.items():
            def corrected(truth, coef=coef, shape=shape):
                return truth + field_basis(truth, FIELD_DEGREE, shape) @ coef

            for label, correction in (("file H", None), (f"H + degree-{FIELD_DEGREE} field", corrected)):
                s = cq.hpatches_samples(tracker, args.folder, k, correction=correction)
                peaks = cq.sample_peaks(s)
                q = cq.quality(s, model, peaks, cq.population(s, cq.match_errors(s, peaks), "valid", cq.INLIER_PX))
                print(f"| {kind} ({fit.tau:.4g}) | 1→{k} | {label} | {q['n']} | {q['nees_median']:.2f} | {q['in95']:.3f} | "
                      f"{q['dac_spearman']:.2f} | {q['dac_spearman_inliers']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
