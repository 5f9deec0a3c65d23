"""Tracking and covariance calibration on held-out REAL image pairs with exact truth.

    .venv/bin/python eval/real_pair_calibration.py [--trackers learned learned-norefine ncc]
        [--weights DIR] [--pairs 40] [--seed 0] [--features 1000] [--folder FRAMES] [--json OUT] [--eig-min X]
        [--coarse-ambiguity K]

Pairs: the validation block of the handheld clip (`train.handheld.split_frames`: frames 392-471 of
../shared/data/handheld_unlabelled/images, never trained on), `--pairs` frames spread evenly over it.
Image A is the real frame as recorded; image B is that frame warped by a random VO-like homography
(rotation +-5 deg, scale 0.93-1.07, corner jitter 2 % of the size, shift +-12 px; `pairs.random_homography`)
and augmented as the training's real pairs are (`handheld.real_augment`: centred motion blur up to
9 px with probability 0.5, gain / offset / gamma / Gaussian blur / noise), seeded by (seed, pair). The
truth of a keypoint p of A is H p in B, exact (B is an interpolated warp of A). Each tracker detects its
own keypoints in A (`--features`) and tracks them into B with no prediction (search centre = p), as
between consecutive frames.

A --weights folder trained with learn_sigma_w / learn_eig_min is run with those learned values
(`trained_covariance`). Per tracker, over the keypoints whose truth lies inside B (8 px margin):
- valid: the share the tracker keeps (its forward-backward / score / border gates);
- within 3 px: the share of the valid tracks with |e| <= 3 px (e = match - truth, px), and of all;
- in 95 % ellipse: the share of the valid tracks with e^T Sigma^-1 e <= 5.991 (chi^2_2; target 0.95);
  also NEES mean / median, of all valid tracks and of those within 3 px (the population whose mean
  NEES the training's NLL and the NEES calibration of tau drive to 2);
- Spearman: the DAC check of `covariance_quality.dac_check` (10 equal-count bins by lambda_max,
  predicted sqrt(mean lambda_max) vs RMS error along the major axis), over the valid tracks and over
  the valid tracks within 3 px (a few gross errors decide a bin's RMS);
- at eig_min: the share of the valid tracks within 3 px whose minor eigenvalue is the clamp's floor
  (where the floor, not the response, sets Sigma). --eig-min X reruns with another floor (a diagnostic);
  --coarse-ambiguity K with the coarse levels' ambiguity covariance (TrackerOptions.coarse_ambiguity).
Prints a markdown table; --json writes every number. Nothing here is used to choose settings of
the shipped trackers on the test clips (KITTI, TartanAir): this is the handheld clip's held-out block.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import covariance_quality as cq  # noqa: E402
from momentba_plugin.covariance.nees import CHI2_2_95, nees  # noqa: E402
from momentba_plugin.frontend.tracker import SimilarityTracker  # noqa: E402
from momentba_plugin.train.handheld import RealFrames, real_augment  # noqa: E402
from momentba_plugin.train.pairs import apply_homography, random_homography  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
FRAMES = DATA / "handheld_unlabelled" / "images"
INLIER_PX = 3.0
MARGIN = 8  #: px: truth this close to B's border does not count
#: tracker name -> (kind, options); learned-norefine: the learned match straight from its own map
TRACKERS = {"learned": ("learned", {}), "learned-norefine": ("learned", {"refine_radius": 0}), "ncc": ("ncc", {})}


def held_out_pairs(folder, pairs: int, seed: int):
    """[(frame index, image A float32 (H, W), image B, H_ab 3x3)] from the validation block of `folder`."""
    frames = RealFrames(folder)
    val = frames.validation
    picks = val[np.linspace(0, len(val) - 1, min(pairs, len(val))).round().astype(int)]
    out = []
    for p, k in enumerate(picks):
        rng = np.random.default_rng([seed, p])
        a = frames.frame(k)
        h, w = a.shape
        H = random_homography(rng, h, w, 5.0, (0.93, 1.07), 0.02, 12.0)
        b = cv2.warpPerspective(a, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out.append((int(k), a, real_augment(rng, b, 9.0, 0.5), H))
    return out


def pair_tracks(tracker: SimilarityTracker, image_a, image_b, H_ab) -> dict:
    """The tracker's keypoints of A tracked into B: errors e (M, 2) px, cov (M, 2, 2) px^2, valid (M,)
    over the M keypoints whose truth lies inside B."""
    kps = tracker.detect(image_a)
    truth = apply_homography(H_ab, kps)
    h, w = image_b.shape
    inside = ((truth >= MARGIN) & (truth <= [w - 1 - MARGIN, h - 1 - MARGIN])).all(1)
    kps, truth = kps[inside], truth[inside]
    res = tracker.track(image_a, image_b, kps)
    return {"e": res.kps - truth, "cov": res.cov, "valid": res.valid.copy()}


def summarise(tracks: list[dict], eig_min: float | None = None) -> dict:
    """The statistics of the module docstring over the tracks of all pairs; with eig_min (px^2) also
    the share of the valid tracks within 3 px whose minor eigenvalue sits at that floor."""
    e = np.concatenate([t["e"] for t in tracks])
    cov = np.concatenate([t["cov"] for t in tracks])
    valid = np.concatenate([t["valid"] for t in tracks])
    out = {"tracks": int(len(valid)), "valid_fraction": float(valid.mean()) if len(valid) else float("nan")}
    e, cov = e[valid], cov[valid]
    err = np.linalg.norm(e, axis=1)
    out["valid"] = int(len(err))
    if len(err) < 20:
        return {**out, "note": "fewer than 20 valid tracks: no statistics"}
    q = nees(e, cov)
    lam, V = np.linalg.eigh(cov)  # ascending: V[:, :, 1] is the major axis
    along = np.einsum("ni,ni->n", e, V[:, :, 1])
    inl = err <= INLIER_PX
    _, _, rho = cq.dac_check(lam[:, 1], along)
    pred, meas, rho_inl = cq.dac_check(lam[inl, 1], along[inl])
    out.update({
        "within_3px_of_valid": float(inl.mean()), "within_3px_of_all": float(inl.sum() / len(valid)),
        "median_error_px": float(np.median(err)), "median_error_inliers_px": float(np.median(err[inl])),
        "in95": float((q <= CHI2_2_95).mean()), "in95_inliers": float((q[inl] <= CHI2_2_95).mean()),
        "nees_mean": float(q.mean()), "nees_median": float(np.median(q)),
        "nees_mean_inliers": float(q[inl].mean()), "nees_median_inliers": float(np.median(q[inl])),
        "dac_spearman": rho, "dac_spearman_inliers": rho_inl,
        "dac_pred_sigma_inliers": pred.round(3).tolist(), "dac_rms_error_inliers": meas.round(3).tolist(),
    })
    if eig_min is not None:
        out["at_floor_inliers"] = float(np.mean(lam[inl, 0] <= eig_min * (1 + 1e-6)))
    return out


def trained_covariance(weights) -> dict:
    """The covariance settings a weights folder's training learned besides tau (`sigma_w` px, `eig_min`
    px^2, where its config had learn_sigma_w / learn_eig_min), as tracker options; {} otherwise. (The
    tracker takes only tau from the weights; these it must be given.)"""
    from momentba_plugin.frontend.learned import load_network

    meta = load_network(weights)[1]
    trained, training = meta.get("covariance_as_trained", {}), meta.get("training", {})
    return {k: float(trained[k]) for k in ("sigma_w", "eig_min") if training.get(f"learn_{k}") and k in trained}


def evaluate(names, pairs, *, weights=None, features=1000, overrides=None) -> dict:
    """{tracker name: summary} over `pairs` (`held_out_pairs`); weights: learned weights folder (None:
    shipped), with its `trained_covariance`; overrides: tracker options for every tracker (diagnostics)."""
    report = {}
    for name in names:
        kind, options = TRACKERS[name]
        if kind == "learned" and weights is not None:
            options = {**options, "weights": str(weights), **trained_covariance(weights)}
        options = {**options, **(overrides or {})}
        tracker = SimilarityTracker(kind, num_features=features, **options)
        report[name] = {"tau": tracker.tau, "sigma_w": tracker.options.sigma_w, "eig_min": tracker.options.eig_min,
                        **summarise([pair_tracks(tracker, a, b, H) for _, a, b, H in pairs], tracker.options.eig_min)}
    return report


def print_table(report: dict, title: str) -> None:
    cols = [("valid", "valid_fraction"), ("within 3 px (valid)", "within_3px_of_valid"),
            ("within 3 px (all)", "within_3px_of_all"), ("median err px", "median_error_px"),
            ("in 95 % ellipse", "in95"), ("in 95 %, <= 3 px", "in95_inliers"), ("NEES median", "nees_median"),
            ("NEES mean, <= 3 px", "nees_mean_inliers"),
            ("DAC Spearman", "dac_spearman"), ("DAC Spearman, <= 3 px", "dac_spearman_inliers"),
            ("at eig_min, <= 3 px", "at_floor_inliers")]
    print(f"\n### {title}\n")
    print("| tracker | tau | sigma_w px | eig_min px^2 | tracks | " + " | ".join(c for c, _ in cols) + " |")
    print("|" + " --- |" * (5 + len(cols)))
    for name, r in report.items():
        cells = [f"{r[k]:.3f}" if isinstance(r.get(k), float) else "-" for _, k in cols]
        print(f"| {name} | {r['tau']:.4g} | {r['sigma_w']:.3g} | {r['eig_min']:.3g} | {r['tracks']} | "
              + " | ".join(cells) + " |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trackers", nargs="+", default=list(TRACKERS), choices=list(TRACKERS))
    ap.add_argument("--weights", default=None, help="learned tracker weights folder (default: the shipped ones)")
    ap.add_argument("--pairs", type=int, default=40, help="held-out pairs (frames of the validation block)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the homographies and augmentations")
    ap.add_argument("--features", type=int, default=1000, help="keypoints per image A")
    ap.add_argument("--folder", default=str(FRAMES), help="real frames (the handheld clip's images/)")
    ap.add_argument("--json", default=None, help="write the report as JSON here")
    ap.add_argument("--eig-min", type=float, default=None,
                    help="diagnostic: this eigenvalue floor (px^2) for every tracker (numbers so chosen are no longer held out)")
    ap.add_argument("--coarse-ambiguity", type=float, default=None,
                    help="TrackerOptions.coarse_ambiguity for every tracker (the coarse levels' ambiguity covariance)")
    args = ap.parse_args(argv)
    overrides = {} if args.eig_min is None else {"eig_min": args.eig_min}
    if args.coarse_ambiguity is not None:
        overrides["coarse_ambiguity"] = args.coarse_ambiguity
    pairs = held_out_pairs(args.folder, args.pairs, args.seed)
    report = evaluate(args.trackers, pairs, weights=args.weights, features=args.features, overrides=overrides)
    print_table(report, f"Held-out real pairs: {len(pairs)} handheld validation frames "
                        f"{pairs[0][0]}-{pairs[-1][0]}, homography truth, seed {args.seed}, weights "
                        f"{args.weights or 'shipped'}" + "".join(f", {k} {v:g}" for k, v in overrides.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"pairs": len(pairs), "frames": [p[0] for p in pairs],
                                               "seed": args.seed, "weights": args.weights or "shipped",
                                               "trackers": report}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
