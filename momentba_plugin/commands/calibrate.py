"""`momentba calibrate SEQUENCE...`: fit the softmax temperature tau on sequences with ground truth.

For each sequence: NCC matches of consecutive frames (see `covstats.collect_matches`), the true
position of every keypoint from depth + poses, the error e = (matched - true) px. Matches whose
true position lies outside the search window are left out (a prediction failure, which no
covariance of that window can describe), as are maps without any estimate (NAN / EMPTY flags).
tau is then fitted so that the mean normalised error e^T Sigma(tau)^-1 e equals 2 (chi^2 with
2 dof): a grid over log10 tau brackets the crossing, bisection in log tau refines it. The
sensitivity to sigma_w is reported by refitting at half and twice the given value.

Writes YAML: {tau, sigma_w, eig_min, eig_max, tracker, kind, nees_mean, nees_median,
fraction_in_95, n, sequences, sigma_w_sensitivity}.
"""
from __future__ import annotations

import logging
import math

from momentba_plugin.covariance.nees import nees, nees_summary

log = logging.getLogger(__name__)

TAU_GRID = (1e-3, 3.0)


def add_arguments(parser):
    parser.add_argument("sequences", nargs="+", metavar="SEQUENCE",
                        help="sequences with depth and ground-truth poses (folders or synthetic:SCENE[:frames[:seed]])")
    parser.add_argument("--sigma-w", type=float, default=15.0, help="window std, px (default 15)")
    parser.add_argument("--eig-min", type=float, default=0.01, help="px^2 (default 0.01)")
    parser.add_argument("--eig-max", type=float, default=400.0, help="px^2 (default 400)")
    parser.add_argument("--covariance", default="anisotropic", help="kind whose tau is fitted (default anisotropic)")
    parser.add_argument("--tracker", default="ncc", choices=["ncc"], help="response source (only ncc exists yet)")
    parser.add_argument("--max-frames", type=int, default=10, help="frames per sequence (default 10)")
    parser.add_argument("--features", type=int, default=400, help="keypoints per frame (default 400)")
    parser.add_argument("--out", default="tau.yaml", help="YAML to write (default tau.yaml)")


def match_errors(matches, model, peaks=None):
    """(e (K, 2) px, Sigma (K, 2, 2) px^2 float64, keep (M,) bool) of the covariance step on M matches
    with truth, for the K kept ones (NAN / EMPTY maps have no estimate); peaks: `locate_peaks` of matches.response, when already computed (they do not depend on tau)."""
    import torch

    from momentba_plugin.covariance import CovFlag, locate_peaks

    with torch.inference_mode():
        peaks = locate_peaks(matches.response, matches.valid) if peaks is None else peaks
        res = model.covariance_at(peaks)
    uv = matches.origin + res.mu.double().numpy() * model.cell_size
    e = uv - matches.uv_true
    keep = (res.flags.numpy() & int(CovFlag.NAN | CovFlag.EMPTY)) == 0
    return e[keep], res.Sigma.double().numpy()[keep], keep


def fit_tau(matches, make_model, target: float = 2.0, grid_points: int = 16, iterations: int = 14, bounds=TAU_GRID):
    """tau with mean NEES = target, by a log-spaced grid then bisection in log tau.

    make_model(tau) -> CovarianceModel (tau may stand for any parameter Sigma grows with, e.g.
    structure_scale); bounds: its search interval. Returns (tau, summary dict at tau, bracketed: bool). When
    no grid interval brackets the target, the grid point closest to it (in log NEES) is returned.
    """
    import numpy as np
    import torch

    from momentba_plugin.covariance import locate_peaks

    with torch.inference_mode():
        peaks = locate_peaks(matches.response, matches.valid)

    def mean_nees(log_tau):
        e, S, _ = match_errors(matches, make_model(float(10.0 ** log_tau)), peaks)
        return nees(e, S).mean()

    grid = np.linspace(math.log10(bounds[0]), math.log10(bounds[1]), grid_points)
    values = np.array([mean_nees(g) for g in grid])
    above = values > target
    cross = np.nonzero(above[:-1] & ~above[1:])[0]  # NEES falls through the target as tau grows
    if len(cross):
        lo, hi = grid[cross[0]], grid[cross[0] + 1]
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if mean_nees(mid) > target else (lo, mid)
        best, bracketed = 0.5 * (lo + hi), True
    else:
        best, bracketed = grid[np.argmin(np.abs(np.log(values / target)))], False
        log.warning("mean NEES %.3g..%.3g over tau in [%g, %g] never crosses %g; using the closest grid point",
                    values.min(), values.max(), 10 ** grid[0], 10 ** grid[-1], target)
    tau = float(10.0 ** best)
    e, S, _ = match_errors(matches, make_model(tau), peaks)
    return tau, nees_summary(e, S), bracketed


def calibration_matches(sequences, *, max_frames, features, search_radius=20, progress=False):
    """NCC matches with ground truth inside the search window, over all `sequences` (specs or paths)."""
    from momentba_plugin.commands.covstats import Matches, collect_matches
    from momentba_plugin.errors import DatasetError
    from momentba_plugin.io import load_sequence

    parts = []
    for spec in sequences:
        m = collect_matches(load_sequence(spec), max_frames=max_frames, features=features,
                            search_radius=search_radius, need_groundtruth=True, progress=progress)
        inside = m.inside_window(search_radius)
        log.info("%s: %d matches, %d with the true position inside the window", spec, len(m), int(inside.sum()))
        parts.append(m.select(inside))
    matches = Matches.concat(parts)
    if len(matches) == 0:
        raise DatasetError(f"calibrate: no match with ground truth inside the search window in {', '.join(sequences)}")
    return matches


def run(args) -> int:
    from pathlib import Path

    import yaml

    from momentba_plugin.covariance import make_covariance
    from momentba_plugin.errors import ConfigError

    if args.covariance in ("constant", "structure"):
        raise ConfigError(f"--covariance: tau has no effect on the '{args.covariance}' kind; use anisotropic or isotropic")
    opts = dict(eig_min=args.eig_min, eig_max=args.eig_max)
    make_covariance(args.covariance, sigma_w=args.sigma_w, **opts)  # validate before the long part
    matches = calibration_matches(args.sequences, max_frames=args.max_frames, features=args.features,
                                  progress=not args.quiet)
    tau, summary, bracketed = fit_tau(
        matches, lambda t: make_covariance(args.covariance, tau=t, sigma_w=args.sigma_w, **opts))
    sensitivity = []
    for sw in (0.5 * args.sigma_w, 2.0 * args.sigma_w):
        t, s, _ = fit_tau(matches, lambda t, sw=sw: make_covariance(args.covariance, tau=t, sigma_w=sw, **opts))
        sensitivity.append({"sigma_w": sw, "tau": t, "fraction_in_95": s["fraction_in_95"], "nees_median": s["nees_median"]})
    # tau fitted at sigma_w, applied unchanged at other sigma_w: how much the window matters
    for sw in (0.5 * args.sigma_w, 2.0 * args.sigma_w):
        e, S, _ = match_errors(matches, make_covariance(args.covariance, tau=tau, sigma_w=sw, **opts))
        s = nees_summary(e, S)
        sensitivity.append({"sigma_w": sw, "tau": tau, "fixed_tau": True, "nees_mean": s["nees_mean"],
                            "fraction_in_95": s["fraction_in_95"]})
    result = {"tau": tau, "sigma_w": args.sigma_w, "eig_min": args.eig_min, "eig_max": args.eig_max,
              "tracker": args.tracker, "kind": args.covariance, **summary, "bracketed": bracketed,
              "sequences": list(args.sequences), "max_frames": args.max_frames, "sigma_w_sensitivity": sensitivity}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(yaml.safe_dump(result, sort_keys=False))
    print(f"tau = {tau:.5g} (sigma_w {args.sigma_w:g} px, {args.tracker}, {args.covariance}); on {summary['n']} matches: "
          f"mean NEES {summary['nees_mean']:.3f}, median {summary['nees_median']:.3f}, "
          f"inside the 95% ellipse {summary['fraction_in_95']:.3f}")
    for row in sensitivity:
        if row.get("fixed_tau"):
            print(f"  sigma_w {row['sigma_w']:g} at the same tau: mean NEES {row['nees_mean']:.3f}, in 95% {row['fraction_in_95']:.3f}")
        else:
            print(f"  sigma_w {row['sigma_w']:g}: refitted tau {row['tau']:.5g}, in 95% {row['fraction_in_95']:.3f}")
    print(f"wrote {args.out}")
    return 0
