"""Tracking accuracy of the front-ends against exact ground truth; prints Markdown tables.

    .venv/bin/python eval/tracking_accuracy.py [--data ../shared/data] [--pairs 20] [--out FILE.md]
                                               [--gap 1] [--inner-coarse-radius N] [--synthetic-only]

Datasets: the TartanAir hospital clip (consecutive frames; truth from depth + poses through
geometry.correspondence.true_correspondences, occlusions removed with the second depth map),
HPatches v_graffiti (image 1 -> k with the homography H_1_k), and synthetic renders
(frames k -> k + --gap of momentba_plugin.synth scenes, truth from their depth + poses;
--synthetic-only skips the real data). --inner-coarse-radius N adds learned / ncc rows with that
TrackerOptions.inner_coarse_radius beside the defaults.
Trackers: learned, ncc (SimilarityTracker), OpenCV pyramidal LK, ORB matching; each with its own
detector, 1000 features (a second TartanAir table gives all but ORB the same Shi-Tomasi keypoints).

Columns: tracks = valid tracks per pair; valid = valid / attempted (keypoints with a visible true
match); <=1/3/5 px = fraction of valid tracks within that error; median = median error of valid
tracks (px); NEES = mean e^T Sigma^-1 e of valid tracks with error <= 3 px (2 if calibrated) and
NEES med = median over all valid tracks.

`--analyse` adds, for the learned tracker with its own detector, where its errors come from: the
fraction within 3 px and the count of valid tracks binned by detector source (score-head keypoint vs
Shi-Tomasi fill-in), peak score, forward-backward error, covariance trace, coarse-level jump and the
second-best peak (`frontend.ambiguity`), on the synthetic pairs (to choose gates) and on TartanAir
(held out).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from momentba_plugin.frontend import make_frontend
from momentba_plugin.frontend.ambiguity import second_peak
from momentba_plugin.geometry.correspondence import true_correspondences

TRACKERS = ("learned", "ncc", "lk", "orb")


def pair_stats(res, truth, visible):
    """Per-pair sums for one tracker: attempted, valid, errors and NEES of valid tracks."""
    ok = res.valid & visible
    e_vec = res.kps[ok] - truth[ok]
    err = np.linalg.norm(e_vec, axis=1)
    nees = np.einsum("ni,nij,nj->n", e_vec, np.linalg.inv(res.cov[ok]), e_vec)
    return {"attempted": int(visible.sum()), "valid": int(ok.sum()), "err": err, "nees": nees}


def summarise(name, stats, n_pairs):
    err = np.concatenate([s["err"] for s in stats]) if stats else np.zeros(0)
    nees = np.concatenate([s["nees"] for s in stats]) if stats else np.zeros(0)
    attempted = sum(s["attempted"] for s in stats)
    valid = sum(s["valid"] for s in stats)
    inl = err <= 3.0
    f = (lambda x: f"{x:.2f}") if len(err) else (lambda x: "-")
    return (f"| {name} | {valid / max(n_pairs, 1):.0f} | {valid / max(attempted, 1):.2f} | "
            f"{f(np.mean(err <= 1))} | {f(np.mean(err <= 3))} | {f(np.mean(err <= 5))} | "
            f"{f(np.median(err)) if len(err) else '-'} | {f(np.mean(nees[inl])) if inl.any() else '-'} | "
            f"{f(np.median(nees)) if len(nees) else '-'} |")


HEADER = ("| tracker | tracks | valid | <=1 px | <=3 px | <=5 px | median px | NEES | NEES med |\n"
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- |")


def evaluate(pairs, trackers, truth_fn, common_detector=None, progress=True, label=""):
    """pairs: list of (image_a, image_b, context); truth_fn(kps, context) -> (uv_b, visible)."""
    rows, timing = [], {}
    for name, tracker in trackers.items():
        stats, t = [], 0.0
        for a, b, ctx in tqdm(pairs, desc=f"{label} {name}", disable=not progress, leave=False):
            kps = (common_detector or tracker).detect(a)
            truth, visible = truth_fn(kps, ctx)
            t0 = time.perf_counter()
            res = tracker.track(a, b, kps)
            t += time.perf_counter() - t0
            stats.append(pair_stats(res, np.nan_to_num(truth), visible))
        rows.append(summarise(name, stats, len(pairs)))
        timing[name] = t / max(len(pairs), 1)
    return "\n".join([HEADER] + rows), timing


def error_sources(tracker, pairs, truth_fn, progress=False):
    """Per valid track of a copy of `tracker` (learned or ncc, own detector) without the ratio test:
    error (px) and the features it is binned by. Returns a dict of (M,) arrays and the pair count."""
    import torch

    from momentba_plugin.frontend import SimilarityTracker

    n = tracker.detector_options.num_features
    tracker = SimilarityTracker(tracker.kind, n, weights=tracker.options.weights, min_peak_ratio=1.0)
    primary_only = SimilarityTracker(tracker.kind, 100_000, weights=tracker.options.weights, fill_texture=np.inf)
    cols = {k: [] for k in ("err", "fill", "score", "fb", "trace", "jump", "margin")}
    for a, b, ctx in tqdm(pairs, desc="error sources", disable=not progress, leave=False):
        kps = tracker.detect(a)
        primary = {tuple(p) for p in primary_only.detect(a).tolist()}
        truth, visible = truth_fn(kps, ctx)
        res = tracker.track(a, b, kps)
        ok = res.valid & visible
        resp = torch.from_numpy(res.response[ok])
        second = second_peak(resp, resp != 0).numpy()
        cols["err"].append(np.linalg.norm(res.kps[ok] - np.nan_to_num(truth[ok]), axis=1))
        cols["fill"].append(np.array([tuple(p) not in primary for p in kps[ok].tolist()], bool))
        cols["score"].append(res.score[ok])
        cols["fb"].append(res.fb_error[ok])
        cols["trace"].append(np.trace(res.cov[ok], axis1=1, axis2=2))
        cols["jump"].append(np.linalg.norm(res.origin[ok] - kps[ok], axis=1))
        cols["margin"].append(res.score[ok] - second)
    feats = {k: np.concatenate(v) for k, v in cols.items()}
    feats["margin_tau"] = feats.pop("margin") / tracker.tau  # ln of the softmax probability ratio
    return feats, len(pairs)


def error_source_table(feats, n_pairs) -> str:
    """Markdown: per feature, quintile bins (or the two detector sources) with count and <=3 px; then
    the ratio test (TrackerOptions.min_peak_ratio) swept over thresholds: tracks per pair and <=3 px."""
    err = feats["err"]
    lines = ["| feature | bin | tracks | <=3 px | median px |", "| --- | --- | --- | --- | --- |"]
    for name in ("fill", "score", "fb", "trace", "jump", "margin_tau"):
        x = feats[name]
        if name == "fill":
            bins = [("score head", ~x), ("fill-in", x)]
        else:
            edges = np.unique(np.quantile(x[np.isfinite(x)], np.linspace(0, 1, 6))) if np.isfinite(x).any() else []
            bins = [(f"{lo:.3g}..{hi:.3g}", (x >= lo) & (x <= hi)) for lo, hi in zip(edges[:-1], edges[1:])]
            if (~np.isfinite(x)).any():
                bins.append(("inf", ~np.isfinite(x)))
        for label, m in bins:
            if m.any():
                lines.append(f"| {name} | {label} | {int(m.sum())} | {np.mean(err[m] <= 3):.2f} | {np.median(err[m]):.2f} |")
    lines += ["", "| min_peak_ratio | tracks/pair | <=3 px | score head <=3 px | fill-in <=3 px |", "| --- | --- | --- | --- | --- |"]
    for ratio in (1.0, 1.5, 2.0, 3.0, 5.0, 8.0):
        keep = feats["margin_tau"] >= np.log(ratio)
        part = lambda m: f"{np.mean(err[m] <= 3):.2f}" if m.any() else "-"
        lines.append(f"| {ratio:g} | {keep.sum() / max(n_pairs, 1):.0f} | {part(keep)} | {part(keep & ~feats['fill'])} | "
                     f"{part(keep & feats['fill'])} |")
    return "\n".join(lines)


def tartanair_pairs(root, n_pairs):
    from momentba_plugin.io import load_sequence
    seq = load_sequence(str(root))
    idx = np.unique(np.linspace(0, len(seq) - 2, n_pairs).astype(int))
    pairs = []
    for i in idx:
        fa, fb = seq[i], seq[i + 1]
        pairs.append((fa.image, fb.image, (fa.depth, fb.depth, seq.groundtruth[i], seq.groundtruth[i + 1], seq.camera)))
    return pairs


def depth_truth(kps, ctx):
    depth_a, depth_b, T_a, T_b, camera = ctx
    uv_b, visible = true_correspondences(kps, depth_a, T_a, T_b, camera, depth_b)
    h, w = depth_a.shape
    inside = visible & (uv_b[:, 0] >= 0) & (uv_b[:, 0] <= w - 1) & (uv_b[:, 1] >= 0) & (uv_b[:, 1] <= h - 1)
    return uv_b, inside


def hpatches_pairs(root):
    img1 = cv2.imread(str(root / "1.ppm"))
    pairs = []
    for k in range(2, 7):
        H = np.loadtxt(root / f"H_1_{k}")
        pairs.append((img1, cv2.imread(str(root / f"{k}.ppm")), H))
    return pairs


def homography_truth(kps, H):
    ph = np.c_[kps, np.ones(len(kps))] @ H.T
    uv = ph[:, :2] / ph[:, 2:3]
    return uv, (uv[:, 0] >= 0) & (uv[:, 0] <= 799) & (uv[:, 1] >= 0) & (uv[:, 1] <= 639)


def synthetic_pairs(scenes, frames, gap: int = 1):
    """Pairs (frame i, frame i + gap) of each rendered scene."""
    from momentba_plugin.synth import render_sequence
    pairs = []
    for name in scenes:
        seq = render_sequence(name, frames, seed=123)
        views = [seq.render(i) for i in range(frames)]
        for i in range(frames - gap):
            j = i + gap
            pairs.append((views[i].image, views[j].image,
                          (views[i].depth, views[j].depth, seq.T_wc[i], seq.T_wc[j], seq.camera)))
    return pairs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data"))
    p.add_argument("--pairs", type=int, default=20, help="TartanAir consecutive pairs (spread over the clip)")
    p.add_argument("--features", type=int, default=1000)
    p.add_argument("--trackers", default=",".join(TRACKERS))
    p.add_argument("--scenes", default="room,hospital", help="synthetic scenes ('' to skip)")
    p.add_argument("--frames", type=int, default=3, help="frames rendered per synthetic scene")
    p.add_argument("--gap", type=int, default=1, help="frame gap of the synthetic pairs")
    p.add_argument("--inner-coarse-radius", type=int, default=None,
                   help="also learned / ncc rows with this TrackerOptions.inner_coarse_radius")
    p.add_argument("--synthetic-only", action="store_true", help="skip the TartanAir and HPatches sections")
    p.add_argument("--weights", default=None, help="learned weights folder (default: the shipped ones)")
    p.add_argument("--out", default=None, help="also write the tables to this Markdown file")
    p.add_argument("--analyse", action="store_true", help="also bin the learned tracker's errors by their likely sources")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    data = Path(args.data)
    progress = not args.quiet and sys.stderr.isatty()
    names = [t for t in args.trackers.split(",") if t]
    opts = {"learned": {"weights": args.weights} if args.weights else {}}
    trackers = {n: make_frontend(n, args.features, **opts.get(n, {})) for n in names}
    if args.inner_coarse_radius is not None:
        for n in [n for n in names if n in ("learned", "ncc")]:
            trackers[f"{n}, inner_coarse_radius {args.inner_coarse_radius}"] = make_frontend(
                n, args.features, inner_coarse_radius=args.inner_coarse_radius, **opts.get(n, {}))
    out = ["# Tracking accuracy", "", f"command: `{' '.join(['python eval/tracking_accuracy.py'] + (argv or sys.argv[1:]))}`", ""]

    def section(title, pairs, truth_fn, **kw):
        table, timing = evaluate(pairs, trackers, truth_fn, progress=progress, label=title, **kw)
        out.extend([f"## {title} ({len(pairs)} pairs)", "", table, "",
                    "track time per pair (s): " + ", ".join(f"{k} {v:.3f}" for k, v in timing.items()), ""])
        print("\n".join(out[-5:]), flush=True)

    def analyse(title, pairs, truth_fn):
        if args.analyse and "learned" in trackers:
            table = error_source_table(*error_sources(trackers["learned"], pairs, truth_fn, progress))
            out.extend([f"## Where the learned errors come from: {title} ({len(pairs)} pairs)", "", table, ""])
            print("\n".join(out[-4:]), flush=True)

    scenes = [s for s in args.scenes.split(",") if s]
    synthetic = synthetic_pairs(scenes, args.frames, args.gap) if scenes else []
    analyse("synthetic (used to choose gates)", synthetic, depth_truth)
    ta = data / "tartanair_hospital_P000"
    if ta.exists() and not args.synthetic_only:
        pairs = tartanair_pairs(ta, args.pairs)
        analyse("TartanAir hospital (held out)", pairs, depth_truth)
        section("TartanAir hospital P000, consecutive frames, own detectors", pairs, depth_truth)
        common = {k: v for k, v in trackers.items() if k != "orb"}
        if common:
            saved = dict(trackers)
            trackers.clear()
            trackers.update(common)
            section("TartanAir hospital P000, consecutive frames, same Shi-Tomasi keypoints", pairs, depth_truth,
                    common_detector=make_frontend("ncc", args.features))
            trackers.clear()
            trackers.update(saved)
    hp = data / "hpatches_v_graffiti"
    if hp.exists() and not args.synthetic_only:
        section("HPatches v_graffiti, image 1 -> k (k = 2..6)", hpatches_pairs(hp), homography_truth)
    if scenes:
        section(f"Synthetic ({', '.join(scenes)}), " + ("consecutive frames" if args.gap == 1 else f"frames k -> k + {args.gap}"),
                synthetic, depth_truth)
    if args.out:
        Path(args.out).write_text("\n".join(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
