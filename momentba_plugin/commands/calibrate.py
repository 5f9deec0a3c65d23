"""`momentba calibrate SEQUENCE... --tracker learned|ncc --out tau.yaml`: fit the tracker's softmax
temperature tau on sequences with ground truth (depth + poses, e.g. synthetic scenes).

Samples: for each consecutive frame pair, the tracker's own keypoints (`detect`) of frame i, tracked
into frame i+1 (`track`, zero-motion prediction, coarse-to-fine), the tracker's final response maps
and their valid cells, and the true position of every keypoint from depth + poses (keypoints
without a visible true position are not tracked). tau is fitted by `covariance.calibration.fit_tau`
(mean NEES = 2) with the tracker's covariance settings (sigma_w, eig_min, eig_max), over one of two
populations:

  valid (default)  every track the tracker keeps (its gates: score, forward-backward, border) whose
                   true position lies inside its search window
  inliers          those with error <= --inlier-px (3) px

Why valid: the tracker's output is what the BA receives, gates included, and the fraction inside
the 95% ellipse is judged on it. With the tracker's eigenvalue floor (eig_min 0.25 px^2) the inlier
NEES cannot reach 2 on synthetic scenes: their errors are far below 0.5 px (NCC median 0.12 px),
so even tau = 1e-3 leaves the mean inlier NEES at 0.26 (ncc) / 0.93 (learned) and the fit stops at
the grid's lower end (the command says so). Fitted on 'valid', tau gave 0.963 (ncc) / 0.955
(learned) inside the 95% ellipse on held-out synthetic scenes, against 0.880 / 0.909 for the inlier
fit (eval/covariance_quality.py). The mean over 'valid' is set in good part by the few gross errors
the gates let through, so the inliers come out under-confident (coverage ~0.99); the report gives
both populations at the fitted tau.

The samples are collected with the tracker at its default tau; its gates depend a little on tau
(a map flagged uninformative is not valid), so the valid population at the fitted tau differs by a
few percent (learned, previous weights, room + corridor: 2499 valid tracks at tau 0.0126, 2629 at 0.0076).

Writes `--out` (tau.yaml) as a VO config, usable as `momentba run SEQ --config tau.yaml` (no other
`--frontend`) or `SimilarityTracker(cfg.frontend.kind, covariance=cfg.frontend.covariance,
**cfg.frontend.options)` with `cfg = momentba_plugin.vo.config.load_config("tau.yaml")`:

    frontend: {kind: ncc, covariance: anisotropic, options: {tau: ..., sigma_w: 15.0, eig_min: 0.25, eig_max: 100.0}}

and the fit's report (populations, sigma_w sensitivity, sequences) beside it as tau.report.yaml.
"""
from __future__ import annotations

import logging

# re-exported: eval/covariance_quality.py and the tests import track_samples from here
from momentba_plugin.evaluation.tracker_samples import LABEL_RADIUS, patch_label, track_samples  # noqa: F401

log = logging.getLogger(__name__)


def add_arguments(parser):
    parser.add_argument("sequences", nargs="+", metavar="SEQUENCE",
                        help="sequences with depth and ground-truth poses (folders or synthetic:SCENE[:frames[:seed]])")
    parser.add_argument("--tracker", default="ncc", choices=["ncc", "learned"], help="whose responses (default ncc)")
    parser.add_argument("--weights", default=None, help="learned tracker: weights folder (default: the shipped ones)")
    parser.add_argument("--covariance", default="anisotropic", help="kind whose tau is fitted (anisotropic|isotropic)")
    parser.add_argument("--population", default="valid", choices=["valid", "inliers"],
                        help="tracks the mean NEES is taken over: valid (default) or inliers within --inlier-px")
    parser.add_argument("--inlier-px", type=float, default=3.0, help="inlier error bound, px (default 3)")
    parser.add_argument("--sigma-w", type=float, default=None, help="window std, px (default: the tracker's, 15)")
    parser.add_argument("--eig-min", type=float, default=None, help="px^2 (default: the tracker's, 0.25)")
    parser.add_argument("--eig-max", type=float, default=None, help="px^2 (default: the tracker's, 100)")
    parser.add_argument("--max-frames", type=int, default=10, help="frames per sequence from --start (default 10)")
    parser.add_argument("--start", type=int, default=0, help="first frame used (default 0)")
    parser.add_argument("--stride", type=int, default=1,
                        help="frames between the pairs (i, i+1) used (default 1: every consecutive pair)")
    parser.add_argument("--features", type=int, default=400, help="keypoints per frame (default 400)")
    parser.add_argument("--out", default="tau.yaml", help="VO config YAML to write (default tau.yaml)")


def sequence_samples(sequence, tracker, *, max_frames: int, start: int = 0, stride: int = 1, progress=False):
    """`track_samples` of frame pairs (i, i+1) of a sequence with depth and ground-truth poses
    (DatasetError otherwise), for i = start, start + stride, ... within the max_frames frames from
    `start`; labels from the sequence's label images. stride 1: every consecutive pair."""
    import numpy as np
    from tqdm import tqdm

    from momentba_plugin.covariance.calibration import Samples
    from momentba_plugin.errors import ConfigError, DatasetError
    from momentba_plugin.geometry.correspondence import true_correspondences

    if start < 0 or stride < 1:
        raise ConfigError(f"frame pairs: expected start >= 0 and stride >= 1, got start {start}, stride {stride}")
    stop = min(len(sequence), start + int(max_frames))
    firsts = range(start, stop - 1, stride)
    if not len(firsts):
        raise DatasetError(f"sequence '{sequence.name}': no frame pair in frames {start}..{stop - 1} "
                           f"({len(sequence)} frames); need at least 2")
    gt = sequence.groundtruth
    parts = []
    cur = None
    for i in tqdm(firsts, desc=f"tracking {sequence.name}", disable=not progress, leave=False):
        prev = cur if cur is not None and stride == 1 else sequence[i]  # consecutive pairs share a frame
        cur = sequence[i + 1]
        if gt is None or prev.depth is None or not (np.isfinite(gt[i]).all() and np.isfinite(gt[i + 1]).all()):
            raise DatasetError(f"sequence '{sequence.name}': frames {i}, {i + 1} lack depth or a ground-truth pose; "
                               "calibration needs both")
        kps = tracker.detect(prev.image)
        uv, visible = true_correspondences(kps, prev.depth, gt[i], gt[i + 1], sequence.camera, depth_b=cur.depth)
        kps = kps[visible]
        labels = None if prev.labels is None else patch_label(prev.labels, kps, LABEL_RADIUS)
        if len(kps):
            parts.append(track_samples(tracker, prev.image, cur.image, kps, uv[visible], labels=labels,
                                       source=f"{sequence.name}:{i}"))
    if not parts:
        raise DatasetError(f"sequence '{sequence.name}': no keypoint with a visible true position in {len(firsts)} frame pairs")
    return Samples.concat(parts)


def population(samples, fit_errors, name: str, inlier_px: float):
    """(N,) bool population mask: 'valid' (tracker-valid, truth in the window) or 'inliers' (also
    error <= inlier_px px); fit_errors: (N, 2) px."""
    import numpy as np

    from momentba_plugin.covariance.calibration import population_mask

    keep = samples.meta["tracker_valid"] & samples.meta["in_window"] & population_mask(fit_errors)
    if name == "inliers":
        keep &= population_mask(fit_errors, inlier_px)
    return np.asarray(keep)


def fit_population(samples, make_model, name: str, inlier_px: float, errors, bounds=None):
    """(TauFit, population mask) of `fit_tau` over the population `name`; errors: (N, 2) px;
    bounds: the parameter's search interval (None: `calibration.TAU_BOUNDS`)."""
    from momentba_plugin.covariance.calibration import TAU_BOUNDS, fit_tau
    from momentba_plugin.errors import DatasetError

    keep = population(samples, errors, name, inlier_px)
    if not keep.any():
        raise DatasetError(f"calibrate: no track in the '{name}' population out of {len(samples)}")
    return fit_tau(samples.select(keep), make_model, bounds=bounds or TAU_BOUNDS), keep


def run(args) -> int:
    from dataclasses import replace
    from pathlib import Path

    import torch
    import yaml

    from momentba_plugin.covariance.calibration import Samples, covariances, match_errors, sample_peaks
    from momentba_plugin.covariance.nees import nees_summary
    from momentba_plugin.errors import ConfigError
    from momentba_plugin.frontend.tracker import SimilarityTracker
    from momentba_plugin.io import load_sequence

    if args.covariance not in ("anisotropic", "isotropic"):
        raise ConfigError(f"--covariance: tau only shapes the anisotropic and isotropic kinds, got '{args.covariance}'")
    if not args.inlier_px > 0:
        raise ConfigError(f"--inlier-px: expected a number > 0, got {args.inlier_px}")
    options = {k: v for k, v in (("sigma_w", args.sigma_w), ("eig_min", args.eig_min), ("eig_max", args.eig_max))
               if v is not None}
    if args.weights:
        options["weights"] = args.weights
    tracker = SimilarityTracker(args.tracker, num_features=args.features, covariance=args.covariance, **options)
    torch.set_num_threads(tracker.options.threads)  # the fits below, as the tracker: 2 threads on a busy machine are 10x slower
    base = tracker.covariance  # the tracker's covariance step; only tau changes below
    samples = Samples.concat([sequence_samples(load_sequence(s), tracker, max_frames=args.max_frames, start=args.start,
                                               stride=args.stride, progress=not args.quiet) for s in args.sequences])
    peaks = sample_peaks(samples)
    e = match_errors(samples, peaks)

    def at(sigma_w):
        return lambda t: replace(base, tau=t, sigma_w=sigma_w)

    fit, keep = fit_population(samples, at(base.sigma_w), args.population, args.inlier_px, e)
    model = replace(base, tau=fit.tau)
    Sigma = covariances(model, peaks)
    populations = {}
    for name in ("inliers", "valid"):
        mask = population(samples, e, name, args.inlier_px)
        populations[name] = {**nees_summary(e[mask], Sigma[mask]),
                             "tau_fitted_on_it": fit.tau if name == args.population else
                             fit_population(samples, at(base.sigma_w), name, args.inlier_px, e)[0].tau}
    sensitivity = []
    for sw in (0.5 * base.sigma_w, 2.0 * base.sigma_w):
        refit, _ = fit_population(samples, at(sw), args.population, args.inlier_px, e)
        same = covariances(replace(model, sigma_w=sw), peaks)
        fixed = nees_summary(e[keep], same[keep])
        sensitivity.append({"sigma_w": sw, "refitted_tau": refit.tau, "refitted_fraction_in_95": refit.summary["fraction_in_95"],
                            "same_tau_nees_mean": fixed["nees_mean"], "same_tau_fraction_in_95": fixed["fraction_in_95"]})
    tracker_options = {"tau": fit.tau, "sigma_w": base.sigma_w, "eig_min": base.eig_min, "eig_max": base.eig_max, **options}
    config = {"frontend": {"kind": args.tracker, "covariance": args.covariance, "options": tracker_options}}
    report = {"tracker": args.tracker, "covariance": args.covariance, "tau": fit.tau, "bracketed": fit.bracketed,
              "population": args.population, "inlier_px": args.inlier_px, "populations": populations,
              "tracks": len(samples), "tracker_valid": int(samples.meta["tracker_valid"].sum()),
              "sigma_w_sensitivity": sensitivity, "sequences": list(args.sequences), "max_frames": args.max_frames,
              "start": args.start, "stride": args.stride,
              "features": args.features, "tracker_options": tracker_options}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"# momentba calibrate: tau of the {args.tracker} tracker ({args.covariance}), mean NEES 2 over the "
                   f"'{args.population}' tracks of {', '.join(args.sequences)}; report: {report_path(out).name}\n"
                   + yaml.safe_dump(config, sort_keys=False))
    report_path(out).write_text(yaml.safe_dump(report, sort_keys=False))
    target = "mean NEES 2" if fit.bracketed else f"mean NEES 2 NOT reached (closest: {fit.summary['nees_mean']:.3g})"
    print(f"tau = {fit.tau:.5g} ({args.tracker}, {args.covariance}, sigma_w {base.sigma_w:g} px, eigenvalues "
          f"[{base.eig_min:g}, {base.eig_max:g}] px^2), {target} over the '{args.population}' tracks")
    for name, s in populations.items():
        print(f"  {name:<8} n {s['n']:>6}: mean NEES {s['nees_mean']:.3f}, median {s['nees_median']:.3f}, inside the "
              f"95% ellipse {s['fraction_in_95']:.3f} (tau fitted on them: {s['tau_fitted_on_it']:.5g})")
    for row in sensitivity:
        print(f"  sigma_w {row['sigma_w']:g}: refitted tau {row['refitted_tau']:.5g} (in 95% {row['refitted_fraction_in_95']:.3f}); "
              f"same tau: mean NEES {row['same_tau_nees_mean']:.3f}, in 95% {row['same_tau_fraction_in_95']:.3f}")
    print(f"wrote {out} (momentba run SEQ --config {out}) and {report_path(out)}")
    return 0


def report_path(out):
    """tau.yaml -> tau.report.yaml (beside the config)."""
    return out.with_name(out.stem + ".report.yaml")
