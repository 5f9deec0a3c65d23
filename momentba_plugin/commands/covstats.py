"""`momentba covstats [SEQUENCE...]`: covariance statistics per feature type, from the VO's own tracker.

The VO's detector and tracker with the VO's settings (`VOConfig`, or `--config YAML`, e.g. a tau.yaml
from `momentba calibrate`; front-end learned unless `--frontend ncc` or the config names another)
track the keypoints of frame i into frame i+1 for the first `--max-frames` frames; the statistics
(median [q1, q3] of tr Σ px², tr Σ as the BA weighs it after the VO's calibration, anisotropy
λmax/λmin and the entropy H(P) of the response softmax) are grouped by the texture class under the
keypoint (labelled synthetic scenes: corner, edge, repetitive, flat; keypoints whose 9x9 patch mixes
classes are counted and left out), with the paper's values beside them ("n/a" where this project does
not know them). Where the sequence has depth and ground-truth poses, the calibration follows: the
RMS error over predicted sigma = sqrt(tr Σ / 2) in 10 bins of equal count (1 = calibrated; the
figure with `--out`). See `momentba_plugin.evaluation.feature_statistics`. Without SEQUENCE: the
labelled synthetic scenes boxes, room and corridor.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

# re-exported for the commands and scripts that import them from here
from momentba_plugin.evaluation.tracker_samples import CLASS_NAMES, MIXED, patch_label  # noqa: F401

log = logging.getLogger(__name__)

#: labelled synthetic scenes used when no SEQUENCE is given
DEFAULT_SEQUENCES = ("synthetic:boxes:4", "synthetic:room:4", "synthetic:corridor:4")


def add_arguments(parser):
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__.split("\n\n", 1)[1]
    parser.add_argument("sequences", nargs="*", metavar="SEQUENCE",
                        help="dataset folders or synthetic:SCENE[:frames[:seed]] (default: "
                             + ", ".join(DEFAULT_SEQUENCES) + ")")
    parser.add_argument("--frontend", choices=("learned", "ncc"), default=None,
                        help="tracker (default: the config's, learned without a config)")
    parser.add_argument("--config", "--calibration", dest="config", metavar="YAML", default=None,
                        help="VO settings (as `momentba run --config`; a tau.yaml of `momentba calibrate` is one)")
    parser.add_argument("--max-frames", type=int, default=4, help="frames per sequence (pairs = frames - 1; default 4)")
    parser.add_argument("--features", type=int, default=None, help="keypoints per frame (default: the VO's, 1000)")
    parser.add_argument("--json", action="store_true", help="print {class: {statistic: {median, q1, q3}, count}}")
    parser.add_argument("--out", metavar="DIR", help="write covstats.json, covstats.md, covstats_histograms.png and covstats_calibration.png here")


def run(args) -> int:
    from dataclasses import replace

    from momentba_plugin.errors import ConfigError
    from momentba_plugin.evaluation import feature_statistics as fs
    from momentba_plugin.vo.config import load_config

    if args.max_frames < 2:
        raise ConfigError(f"--max-frames: expected an integer >= 2, got {args.max_frames}")
    if args.features is not None and args.features < 1:
        raise ConfigError(f"--features: expected an integer >= 1, got {args.features}")
    config = fs.stats_config(load_config(args.config) if args.config else None, args.frontend)
    if args.features is not None:
        config = replace(config, frontend=replace(config.frontend, num_features=args.features))
    result = fs.feature_statistics(args.sequences or DEFAULT_SEQUENCES, config, pairs=args.max_frames - 1)
    table, samples, st = result["table"], result["samples"], result["settings"]
    names = ", ".join(result["sequences"])
    if args.out:
        from momentba_plugin.evaluation.figures import plot_calibration, plot_feature_histograms

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "covstats.json").write_text(json.dumps({"settings": st, "sequences": result["sequences"],
                                                       "classes": table, "mixed_excluded": result["mixed"],
                                                       "paper_medians": fs.PAPER_MEDIANS}, indent=2))
        (out / "covstats.md").write_text(result["markdown"] + "\n")
        plot_feature_histograms(samples, out / "covstats_histograms.png",
                                f"{names}: {len(samples)} tracks, {st['frontend']} tracker, tau={st['tau']:g}")
        if np.isfinite(samples.error).all(1).any():
            plot_calibration(_calibration_series(samples, st), out / "covstats_calibration.png",
                             f"{st['frontend']}: error vs predicted σ (truth: depth + poses)")
        log.info("wrote %s", out / "covstats_histograms.png")
    if args.json:
        print(json.dumps(table, indent=2))
        return 0
    print(f"{names}: {len(samples)} valid tracks over {st['pairs']} pair(s) per sequence; the VO's {st['frontend']} "
          f"tracker ({st['num_features']} features), anisotropic moments, tau={st['tau']:g}, sigma_w={st['sigma_w']:g} px, "
          f"eigenvalues in [{st['eig_min']:g}, {st['eig_max']:g}] px^2; BA weights: "
          + ("as the moments" if st["calibration"] is None else
             "calibrated (magnitude_exponent, anisotropy_exponent, reference_px2) = " + str(tuple(st["calibration"]))))
    print(result["markdown"])
    print("paper: only the range of the anisotropy medians (1.6-3.6) is known here; n/a = not known")
    if result["mixed"]:
        print(f"left out: {result['mixed']} keypoints whose 9x9 patch mixes texture classes")
    _print_calibration(samples, st)
    return 0


def _calibration_series(samples, settings) -> list:
    """[(label, cov, error)] for the calibration figure: the moments, and the BA's weights where they differ."""
    series = [("moments", samples.sigma, samples.error)]
    if settings["calibration"] is not None:
        series.append(("as the BA weighs them", samples.sigma_ba, samples.error))
    return series


def _print_calibration(samples, settings) -> None:
    """RMS error / predicted sigma over the 10 bins of `figures.calibration_bins` (1 = calibrated)."""
    from momentba_plugin.evaluation.figures import calibration_bins

    n = int(np.isfinite(samples.error).all(1).sum())
    if not n:
        print("error vs predicted sigma: no true positions (needs depth + ground-truth poses)")
        return
    for label, cov, error in _calibration_series(samples, settings):
        b = calibration_bins(cov, error)
        ratio = b["rms"] / b["sigma"]
        print(f"error vs predicted sigma ({label}, {n} tracks with truth): RMS error / sigma per bin "
              f"{ratio.min():.2f}..{ratio.max():.2f}, median {np.median(ratio):.2f} (1 = calibrated; "
              f"sigma {b['sigma'][0]:.2f}..{b['sigma'][-1]:.2f} px)")
