"""Covariance quality report with the trackers' own responses: does Sigma tell the truth about the match error?

    .venv/bin/python eval/covariance_quality.py [--trackers ncc learned] [--population valid]
                                                [--calibration ncc.yaml ...] [--frames 6] [--json OUT]

Per tracker (`SimilarityTracker(kind)` with its shipped settings, or a --calibration YAML's options:
detector, coarse-to-fine search, validity gates, covariance eigenvalues clamped to [0.25, 100] px^2):
1. Samples on TRAINING synthetic scenes (room, corridor; seed 1): the tracker's keypoints of frame
   i tracked into frame i+1 (zero-motion prediction), truth from depth + poses
   (`momentba calibrate`'s `sequence_samples`). tau is fitted there (mean NEES = 2) over both
   populations ('valid': every track the tracker keeps whose truth lies in its search window;
   'inliers': those with error <= 3 px); --population picks the one the quality tables use, unless
   --calibration gives a `momentba calibrate` YAML for the tracker. The other kinds' parameters
   (isotropic tau, structure scale) are fitted the same way.
2. On HELD-OUT data — other synthetic scenes and seed (office, warehouse, boxes, street; seed 2), the
   TartanAir hospital clip (depth + poses, 2x --frames frames) and HPatches v_graffiti (homography
   truth; keypoints of image 1 tracked into images 2 and 3 from a prediction = truth + uniform +-6 px)
   and the same clip sampled over its whole length (every 8th pair, 24 pairs)
   — over the 'valid' tracks: NEES mean / median, the fraction inside the 95% ellipse (chi^2_2 5.991;
   target 0.95 +- 0.03), the DAC check (10 equal-count bins by lambda_max: RMS error along the major
   axis vs predicted sqrt(mean lambda_max), Spearman >= 0.9; also over the valid tracks within 3 px,
   since a few gross errors decide a bin's RMS), and on 'edge' texture the error variance
   along / across the major axis next to the predicted one.
3. Gross errors (> 5 px): their share among all tracks with truth and among all valid ones, truth
   inside the window or not (what the tracker's gates let through); the coverage of every valid
   track, and of the valid tracks within 5 px (sub-pixel over-confidence vs gross mismatches).
4. Calibrated on the domain: tau fitted on one part of a real data set (TartanAir frames 0-47; HPatches
   1->2) and applied to another part (TartanAir pairs from frame 60 on; HPatches 1->3).
Prints markdown tables.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from momentba_plugin.commands.calibrate import fit_population, population, sequence_samples, track_samples  # noqa: E402
from momentba_plugin.covariance.calibration import Samples, covariances, match_errors, sample_peaks  # noqa: E402
from momentba_plugin.covariance.nees import CHI2_2_95, nees  # noqa: E402
from momentba_plugin.frontend.tracker import SimilarityTracker  # noqa: E402
from momentba_plugin.errors import DatasetError  # noqa: E402
from momentba_plugin.io import load_sequence  # noqa: E402
from momentba_plugin.io.images import read_unchanged  # noqa: E402

TRAIN = ["synthetic:room:{n}:1", "synthetic:corridor:{n}:1"]
HELD_OUT = ["synthetic:office:{n}:2", "synthetic:warehouse:{n}:2", "synthetic:boxes:{n}:2", "synthetic:street:{n}:2"]
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
KINDS = ("anisotropic", "isotropic", "constant", "structure")
#: the TartanAir clip sampled over its whole length: pairs (i, i+1) for i = 0, 8, 16, ... (24 pairs)
TARTANAIR_SPREAD = "TartanAir hospital P000, 24 pairs over the clip"
TARTANAIR_SPREAD_STRIDE = 8
INLIER_PX = 3.0
GROSS_PX = 5.0


def synthetic_samples(tracker, specs, frames):
    return Samples.concat([sequence_samples(load_sequence(s.format(n=frames)), tracker, max_frames=frames) for s in specs])


def hpatches_samples(tracker, folder: Path, target: int, offset=6.0, seed=0, correction=None) -> Samples:
    """The tracker's keypoints of image 1 tracked into image `target` from truth + uniform(+-offset).
    correction: None, or a function moving the homography's truth (M, 2) px in image `target`
    (`eval/hpatches_truth.py`)."""
    img1 = read_unchanged(folder / "1.ppm")
    imgk = read_unchanged(folder / f"{target}.ppm")
    kps = tracker.detect(img1)
    H = load_homography(folder, target)
    p = np.c_[kps, np.ones(len(kps))] @ H.T
    truth = p[:, :2] / p[:, 2:3]
    if correction is not None:
        truth = correction(truth)
    inside = (truth >= 0).all(1) & (truth[:, 0] <= imgk.shape[1] - 1) & (truth[:, 1] <= imgk.shape[0] - 1)
    kps, truth = kps[inside], truth[inside]
    predicted = truth + np.random.default_rng(seed).uniform(-offset, offset, truth.shape)
    return track_samples(tracker, img1, imgk, kps, truth, predicted=predicted, source=f"hpatches 1-{target}")


def dac_check(lam_major, along, bins: int = 10):
    """DAC-style check: (predicted sigma per bin (px), measured RMS error along the major axis per bin
    (px), their Spearman rank correlation) over `bins` equal-count bins by lambda_max (px^2)."""
    parts = np.array_split(np.argsort(lam_major, kind="stable"), bins)
    pred = np.array([np.sqrt(lam_major[b].mean()) for b in parts])
    meas = np.array([np.sqrt(np.mean(along[b] ** 2)) for b in parts])
    rho = float(spearmanr(pred, meas).statistic) if np.ptp(pred) > 0 else float("nan")
    return pred, meas, rho


def load_homography(folder: Path, k: int) -> np.ndarray:
    """HPatches' H_1_k (3x3, image 1 -> image k px); DatasetError naming the file otherwise."""
    path = folder / f"H_1_{k}"
    try:
        H = np.loadtxt(path)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: expected a 3x3 homography ({exc})") from exc
    if H.shape != (3, 3):
        raise DatasetError(f"{path}: expected a 3x3 homography, got shape {H.shape}")
    return H


def quality(samples: Samples, model, peaks, keep) -> dict:
    """NEES, 95% coverage, DAC bins and the edge along/across check over the samples in `keep`."""
    e = match_errors(samples, peaks)[keep]
    S = covariances(model, peaks)[keep]
    q = nees(e, S)
    out = {"n": int(len(q)), "nees_mean": float(q.mean()), "nees_median": float(np.median(q)),
           "in95": float((q <= CHI2_2_95).mean())}
    lam, V = np.linalg.eigh(S)  # ascending: V[:, :, 1] major axis
    along = np.einsum("ni,ni->n", e, V[:, :, 1])
    across = np.einsum("ni,ni->n", e, V[:, :, 0])
    pred, meas, out["dac_spearman"] = dac_check(lam[:, 1], along)
    out["dac_pred_sigma"] = pred.round(3).tolist()
    out["dac_rms_error"] = meas.round(3).tolist()
    inlier = np.linalg.norm(e, axis=1) <= INLIER_PX
    _, _, out["dac_spearman_inliers"] = dac_check(lam[inlier, 1], along[inlier])
    edge = samples.meta["label"][keep] == 2
    if edge.sum() >= 20:
        out["edge"] = {"n": int(edge.sum()), "var_along": float(np.var(along[edge])), "var_across": float(np.var(across[edge])),
                       "pred_along": float(lam[edge, 1].mean()), "pred_across": float(lam[edge, 0].mean())}
    return out


def gross_errors(samples: Samples, model, peaks) -> dict:
    """Gross errors (> GROSS_PX) among all tracks with truth and among the tracker-valid ones (truth
    anywhere), and the NEES of the valid tracks within GROSS_PX."""
    e = match_errors(samples, peaks)
    err = np.linalg.norm(np.nan_to_num(e, nan=np.inf), axis=1)
    valid = samples.meta["tracker_valid"] & np.isfinite(err)
    gross = err > GROSS_PX
    small = valid & ~gross
    S = covariances(model, peaks)
    q_valid = nees(e[valid], S[valid])
    q = nees(e[small], S[small])
    return {"tracks": int(len(err)), "valid": int(valid.sum()),
            "valid_outside_window": int((valid & ~samples.meta["in_window"]).sum()),
            "in95_all_valid": float((q_valid <= CHI2_2_95).mean()),
            "gross_all": float(gross.mean()), "gross_valid": float(gross[valid].mean()),
            "gross_caught": float(1.0 - (gross & valid).sum() / max(1, gross.sum())),
            "in95_within_5px": float((q <= CHI2_2_95).mean()), "nees_median_within_5px": float(np.median(q)),
            "median_error_within_5px": float(np.median(err[small])),
            "at_eig_min_within_5px": float(np.mean(np.linalg.eigvalsh(S[small])[:, 0] <= model.eig_min * (1 + 1e-6)))}


def fit_models(train: Samples, tracker, population_name: str, tau: float | None) -> tuple[dict, dict]:
    """(model per kind, fitted parameters): the tracker's covariance settings with tau / structure_scale
    fitted on `train` over the population (tau of the anisotropic kind given by `tau` when not None)."""
    e = match_errors(train, sample_peaks(train))
    base = tracker.covariance
    fits = {}
    for kind in ("anisotropic", "isotropic"):
        if kind == "anisotropic" and tau is not None:
            fits[kind] = tau
            continue
        fits[kind] = fit_population(train, lambda t, k=kind: replace(base, kind=k, tau=t), population_name, INLIER_PX, e)[0].tau
    fits["structure"] = fit_population(train, lambda s: replace(base, kind="structure", structure_scale=s),
                                       population_name, INLIER_PX, e, bounds=(1e-5, 10.0))[0].tau
    models = {"anisotropic": replace(base, kind="anisotropic", tau=fits["anisotropic"]),
              "isotropic": replace(base, kind="isotropic", tau=fits["isotropic"]),
              "constant": replace(base, kind="constant"),
              "structure": replace(base, kind="structure", structure_scale=fits["structure"])}
    return models, fits


def calibration_options(paths) -> dict:
    """{tracker kind: tracker options (tau, sigma_w, eig_min, eig_max)} from `momentba calibrate` YAMLs (VO configs)."""
    from momentba_plugin.vo.config import load_config

    return {cfg.frontend.kind: dict(cfg.frontend.options) for cfg in (load_config(p) for p in paths or ())}


def evaluate_tracker(kind: str, args, options: dict) -> dict:
    """The report's numbers for one tracker kind; options: its tracker options (a calibration's, or none)."""
    tracker = SimilarityTracker(kind, num_features=args.features, **options)
    shipped_tau = tracker.tau  # the kind's shipped tau, or the calibration's when options give one
    given_tau = shipped_tau if "tau" in options else None
    train = synthetic_samples(tracker, TRAIN, args.frames)
    train_peaks = sample_peaks(train)
    e_train = match_errors(train, train_peaks)
    taus = {name: fit_population(train, lambda t: replace(tracker.covariance, tau=t), name, INLIER_PX, e_train)[0].tau
            for name in ("valid", "inliers")}
    models, fits = fit_models(train, tracker, args.population, given_tau)
    datasets = {"train (synthetic room, corridor)": train,
                "held-out synthetic (office, warehouse, boxes, street)": synthetic_samples(tracker, HELD_OUT, args.frames)}
    if (DATA / "tartanair_hospital_P000").is_dir():
        tartanair = load_sequence(str(DATA / "tartanair_hospital_P000"))
        datasets["TartanAir hospital P000"] = sequence_samples(tartanair, tracker, max_frames=2 * args.frames)
        datasets[TARTANAIR_SPREAD] = sequence_samples(tartanair, tracker, max_frames=len(tartanair),
                                                      stride=TARTANAIR_SPREAD_STRIDE)
    if (DATA / "hpatches_v_graffiti").is_dir():
        for k in (2, 3):
            datasets[f"HPatches v_graffiti 1-{k}"] = hpatches_samples(tracker, DATA / "hpatches_v_graffiti", k)
    results, tau_rows, gross = {}, {}, {}
    for name, s in datasets.items():
        peaks = sample_peaks(s)
        keep = population(s, match_errors(s, peaks), "valid", INLIER_PX)
        results[name] = {k: quality(s, models[k], peaks, keep) for k in KINDS}
        tau_rows[name] = {f"{label} {t:.4g}": quality(s, replace(tracker.covariance, tau=t), peaks, keep)["in95"]
                          for label, t in (("tracker's" if given_tau else "shipped", shipped_tau), ("fit on valid", taus["valid"]),
                                           ("fit on inliers", taus["inliers"]))}
        gross[name] = gross_errors(s, models["anisotropic"], peaks)
    domain = domain_calibration(tracker, datasets, tartanair if TARTANAIR_SPREAD in datasets else None)
    return {"shipped_tau": shipped_tau, "tau_by_population": taus, "fitted": fits, "domain": domain, "tau_source":
            "--calibration" if given_tau is not None else f"fit on the training scenes, '{args.population}' population",
            "eig_min": tracker.covariance.eig_min, "eig_max": tracker.covariance.eig_max, "results": results,
            "tau_choice_in95": tau_rows, "gross": gross}


def domain_calibration(tracker, datasets: dict, tartanair=None) -> list:
    """tau fitted (valid population, mean NEES 2) on one part of a real data set and applied to another
    part of it: TartanAir pairs of frames 0-47 -> the spread pairs from frame 60 on; HPatches 1->2 ->
    1->3. What a user who calibrates on their own data gets. tartanair: the loaded clip (None: no
    TartanAir rows). Rows: {fit, eval, tau, n, nees_mean, nees_median, in95, dac_spearman,
    dac_spearman_inliers}."""
    parts = {}
    if tartanair is not None:
        spread = datasets[TARTANAIR_SPREAD]
        later = np.array([int(src.rsplit(":", 1)[1]) >= 60 for src in spread.meta["source"]])
        parts["TartanAir frames 0-47 (24 pairs)"] = (
            sequence_samples(tartanair, tracker, max_frames=48, stride=2),
            [("TartanAir pairs from frame 60 on", spread.select(later))])
    if "HPatches v_graffiti 1-2" in datasets:
        parts["HPatches v_graffiti 1-2"] = (datasets["HPatches v_graffiti 1-2"],
                                            [("HPatches v_graffiti 1-3", datasets["HPatches v_graffiti 1-3"])])
    rows = []
    for fit_name, (fit_samples, targets) in parts.items():
        fit_peaks = sample_peaks(fit_samples)
        fit, _ = fit_population(fit_samples, lambda t: replace(tracker.covariance, tau=t), "valid", INLIER_PX,
                                match_errors(fit_samples, fit_peaks))
        model = replace(tracker.covariance, tau=fit.tau)
        for eval_name, s, peaks in [(fit_name + " (fit data)", fit_samples, fit_peaks),
                                    *((name, t, sample_peaks(t)) for name, t in targets)]:
            q = quality(s, model, peaks, population(s, match_errors(s, peaks), "valid", INLIER_PX))
            rows.append({"fit": fit_name, "eval": eval_name, "tau": fit.tau,
                         **{k: q[k] for k in ("n", "nees_mean", "nees_median", "in95", "dac_spearman",
                                                   "dac_spearman_inliers")}})
    return rows


def markdown_table(title: str, header, rows) -> None:
    """Print `title`, then a markdown table: header (column names; the first two left-aligned) and rows of cells."""
    header = list(header)
    print(f"\n{title}\n")
    print("| " + " | ".join(header) + " |")
    print("| " + " | ".join("---" if i < 2 else "---:" for i in range(len(header))) + " |")
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")


def per_dataset(report: dict):
    """(tracker kind, data name, its per-kind results) over the report."""
    for kind, rep in report.items():
        for name, per in rep["results"].items():
            yield kind, name, per


def print_tables(report: dict) -> None:
    markdown_table("Covariance quality, anisotropic kind, over the valid tracks (truth inside the search window):",
                   ["tracker", "data", "tau", "n", "NEES mean", "NEES median", "in 95% ellipse", "DAC Spearman",
                    f"DAC Spearman, errors <= {INLIER_PX:g} px"],
                   [(kind, name, f"{report[kind]['fitted']['anisotropic']:.4g}", r["n"], f"{r['nees_mean']:.3g}",
                     f"{r['nees_median']:.3g}", f"{r['in95']:.3f}", f"{r['dac_spearman']:.3f}",
                     f"{r['dac_spearman_inliers']:.3f}")
                    for kind, name, per in per_dataset(report) for r in [per["anisotropic"]]])
    for kind, rep in report.items():
        choice = rep["tau_choice_in95"]
        markdown_table(f"{kind}: inside the 95% ellipse at the tracker's tau and at tau fitted on the training scenes "
                       "over each population", ["data", *next(iter(choice.values()))],
                       [(name, *(f"{v:.3f}" for v in row.values())) for name, row in choice.items()])
    markdown_table("Kinds (parameters fitted on the training scenes): inside the 95% ellipse / DAC Spearman",
                   ["tracker", "data", *KINDS],
                   [(kind, name, *(f"{per[k]['in95']:.3f} / {per[k]['dac_spearman']:.2f}" for k in KINDS))
                    for kind, name, per in per_dataset(report)])
    markdown_table("Calibrated on the domain: tau fitted (valid tracks, mean NEES 2) on one part of a real data set, "
                   "applied to another (anisotropic)",
                   ["tracker", "tau fitted on", "evaluated on", "tau", "n", "NEES mean", "NEES median", "in 95% ellipse",
                    "DAC Spearman", f"DAC Spearman, errors <= {INLIER_PX:g} px"],
                   [(kind, r["fit"], r["eval"], f"{r['tau']:.4g}", r["n"], f"{r['nees_mean']:.3g}", f"{r['nees_median']:.3g}",
                     f"{r['in95']:.3f}", f"{r['dac_spearman']:.3f}", f"{r['dac_spearman_inliers']:.3f}")
                    for kind, rep in report.items() for r in rep["domain"]])
    markdown_table("DAC bins (anisotropic): predicted sigma_max (px) -> measured RMS error along the major axis (px)",
                   ["tracker", "data", "predicted", "measured"],
                   [(kind, name, " ".join(f"{v:.2f}" for v in r["dac_pred_sigma"]), " ".join(f"{v:.2f}" for v in r["dac_rms_error"]))
                    for kind, name, per in per_dataset(report) for r in [per["anisotropic"]]])
    markdown_table("Edges (synthetic 'edge' texture, anisotropic): error variance along / across the major axis (px^2)",
                   ["tracker", "data", "n", "var along", "var across", "predicted along", "predicted across"],
                   [(kind, name, ed["n"], *(f"{ed[k]:.3g}" for k in ("var_along", "var_across", "pred_along", "pred_across")))
                    for kind, name, per in per_dataset(report) for ed in [per["anisotropic"].get("edge")] if ed])
    markdown_table(f"Gross errors (> {GROSS_PX:g} px) and the tracker's gates; coverage of all valid tracks and of "
                   f"those within {GROSS_PX:g} px",
                   ["tracker", "data", "tracks", "valid", "valid, truth outside window", "in 95%, all valid",
                    "gross, all", "gross, valid", "gross caught by gates", "in 95% within 5 px",
                    "NEES median within 5 px", "median error within 5 px", "Sigma at eig_min within 5 px"],
                   [(kind, name, g["tracks"], g["valid"], g["valid_outside_window"],
                     *(f"{g[k]:.3f}" for k in ("in95_all_valid", "gross_all", "gross_valid", "gross_caught", "in95_within_5px")),
                     f"{g['nees_median_within_5px']:.3g}", f"{g['median_error_within_5px']:.3g}",
                     f"{g['at_eig_min_within_5px']:.3f}")
                    for kind, rep in report.items() for name, g in rep["gross"].items()])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trackers", nargs="+", default=["ncc", "learned"], choices=["ncc", "learned"])
    ap.add_argument("--population", default="valid", choices=["valid", "inliers"],
                    help="tracks tau is fitted on (default valid; the report shows both)")
    ap.add_argument("--calibration", nargs="*", help="tau YAMLs from `momentba calibrate` (per tracker kind)")
    ap.add_argument("--frames", type=int, default=6, help="frames per synthetic sequence (TartanAir: twice)")
    ap.add_argument("--features", type=int, default=400)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the fits (the trackers use their own, 1)")
    ap.add_argument("--json", help="also write the numbers here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    given = calibration_options(args.calibration)
    report = {}
    for kind in args.trackers:
        report[kind] = evaluate_tracker(kind, args, given.get(kind, {}))
        print(f"{kind}: tracker's tau {report[kind]['shipped_tau']:.4g}; fitted {json.dumps(report[kind]['fitted'])} "
              f"({report[kind]['tau_source']}); tau by population {json.dumps(report[kind]['tau_by_population'])}; "
              f"eigenvalues clamped to [{report[kind]['eig_min']:g}, {report[kind]['eig_max']:g}] px^2", flush=True)
    print()
    print_tables(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
