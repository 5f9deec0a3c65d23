"""`momentba covstats SEQUENCE`: covariance statistics (trace, anisotropy, entropy) per texture class.

Pipeline (a stand-in until the tracker exists): Shi-Tomasi corners (`cv2.goodFeaturesToTrack`)
plus gradient-energy maxima (so edges and repetitive texture get points too) in frame i, NCC response
maps in frame i+1 centred on the same position (a zero-motion prediction, no ground truth used),
then the covariance step. Matches are grouped by the texture label under the keypoint where the
sequence has labels (synthetic scenes: corner, edge, repetitive, flat), else all in "all".

Label rule: a keypoint belongs to a class only when its whole matching patch ((2p+1)^2, 9x9) carries
that one label; a patch that straddles two classes (typically a "flat" wall pixel next to a poster
frame or a door: a detector needs gradient, and on a flat surface it finds it only at such borders)
is MIXED and left out of the per-class statistics (counted in the output).

`momentba calibrate` and `eval/covariance_quality.py` use the tracker's own responses instead
(`commands/calibrate.py`); they reuse `patch_label`.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

#: class names by label value (synthetic labels: 0 flat, 1 corner-rich, 2 edge, 3 repetitive)
CLASS_NAMES = ("flat", "corner", "edge", "repetitive")
#: label of a keypoint whose patch mixes classes (-1: the sequence has no labels)
MIXED = -2
STATISTICS = ("trace", "anisotropy", "entropy")


def add_arguments(parser):
    parser.add_argument("sequence", metavar="SEQUENCE", help="dataset folder or synthetic:SCENE[:frames[:seed]]")
    parser.add_argument("--json", action="store_true", help="print {class: {statistic: {median, q1, q3}, count}}")
    parser.add_argument("--out", metavar="DIR", help="write covstats.json and covstats_histograms.png here")
    parser.add_argument("--tau", type=float, default=None, help="softmax temperature (default: --calibration, else 0.02)")
    parser.add_argument("--calibration", metavar="YAML", help="tau.yaml written by `momentba calibrate`")
    parser.add_argument("--sigma-w", type=float, default=15.0, help="window std, px (default 15)")
    parser.add_argument("--max-frames", type=int, default=10, help="frames to use (pairs = frames - 1; default 10)")
    parser.add_argument("--features", type=int, default=400, help="keypoints per frame (default 400)")
    parser.add_argument("--covariance", default="anisotropic", help="anisotropic|isotropic|constant|structure")


@dataclass
class Matches:
    """NCC matches of consecutive frame pairs, concatenated over pairs (M matches).

    response/valid: (M, S, S) float32 / bool torch maps; label: (M,) int8 texture class of the
    keypoint's patch (-1 = no labels, MIXED = the patch straddles classes).
    """

    response: object
    valid: object
    label: object

    def __len__(self):
        return len(self.label)

    @staticmethod
    def concat(parts) -> "Matches":
        import numpy as np
        import torch

        parts = list(parts)
        return Matches(torch.cat([p.response for p in parts]), torch.cat([p.valid for p in parts]),
                       np.concatenate([p.label for p in parts]))


def detect_keypoints(grey_u8, n: int):
    """Up to n keypoints (N, 2) float64 px (x, y): half Shi-Tomasi corners (`cv2.goodFeaturesToTrack`),
    half local maxima of the gradient energy tr(structure tensor) away from those corners, so that
    edges and repetitive texture are sampled too. A stand-in until the tracker's detector exists."""
    import cv2
    import numpy as np

    corners = cv2.goodFeaturesToTrack(grey_u8, maxCorners=max(1, int(n) // 2), qualityLevel=1e-3, minDistance=6,
                                      blockSize=5)
    corners = np.zeros((0, 2)) if corners is None else corners.reshape(-1, 2).astype(np.float64)
    g = grey_u8.astype(np.float32)
    energy = cv2.boxFilter(cv2.Sobel(g, cv2.CV_32F, 1, 0) ** 2 + cv2.Sobel(g, cv2.CV_32F, 0, 1) ** 2, -1, (5, 5))
    peaks = (energy == cv2.dilate(energy, np.ones((7, 7), np.uint8))) & (energy > 1e-3 * energy.max())
    for x, y in np.rint(corners).astype(int):  # keep the two sets apart
        peaks[max(0, y - 6):y + 7, max(0, x - 6):x + 7] = False
    ys, xs = np.nonzero(peaks)
    order = np.argsort(-energy[ys, xs], kind="stable")[: max(0, int(n) - len(corners))]
    return np.concatenate([corners, np.stack([xs[order], ys[order]], 1).astype(np.float64)])


def patch_label(labels, kp, radius: int):
    """(N,) int8 class of the (2r+1)^2 patch around each keypoint kp (N, 2) (x, y px, rounded) in the
    label image (H, W): the label when the whole patch (clipped to the image) has one, MIXED otherwise."""
    import numpy as np

    H, W = labels.shape
    r = np.rint(kp).astype(int)
    off = np.arange(-radius, radius + 1)
    ys = np.clip(r[:, 1, None] + off, 0, H - 1)
    xs = np.clip(r[:, 0, None] + off, 0, W - 1)
    patch = labels[ys[:, :, None], xs[:, None, :]]  # (N, K, K)
    centre = patch[:, radius, radius]
    pure = (patch == centre[:, None, None]).all((1, 2))
    return np.where(pure, centre, MIXED).astype(np.int8)


def collect_matches(sequence, *, max_frames=10, features=400, search_radius=20, patch_radius=4, progress=False) -> Matches:
    """Detect in frame i (`detect_keypoints`), NCC-match in frame i+1 around the same position, for
    the first `max_frames` frames; labels from the sequence's label images where it has them."""
    import numpy as np
    from tqdm import tqdm

    from momentba_plugin.errors import DatasetError
    from momentba_plugin.frontend.image import to_grey_float32
    from momentba_plugin.frontend.ncc_response import ncc_response_maps

    n = min(len(sequence), int(max_frames))
    if n < 2:
        raise DatasetError(f"sequence '{sequence.name}': need at least 2 frames, got {n}")
    parts = []
    prev = sequence[0]
    for i in tqdm(range(n - 1), desc=f"matching {sequence.name}", disable=not progress, leave=False):
        cur = sequence[i + 1]
        kp = detect_keypoints(np.rint(to_grey_float32(prev.image) * 255).astype(np.uint8), features)
        response, valid = ncc_response_maps(prev.image, cur.image, kp, kp, patch_radius, search_radius)
        label = np.full(len(kp), -1, dtype=np.int8)
        if prev.labels is not None and len(kp):
            label = patch_label(prev.labels, kp, patch_radius)
        parts.append(Matches(response, valid, label))
        prev = cur
    return Matches.concat(parts)


def quartiles(values) -> dict:
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"median": None, "q1": None, "q3": None}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3)}


def statistics_by_class(stats: dict, label) -> dict:
    """{class: {statistic: quartiles, "count"}} for per-match statistics (dict of (M,) arrays)."""
    import numpy as np

    label = np.asarray(label)
    groups = {name: label == k for k, name in enumerate(CLASS_NAMES)} if (label >= 0).any() else {"all": np.ones(len(label), bool)}
    return {name: {**{s: quartiles(stats[s][m]) for s in STATISTICS}, "count": int(m.sum())} for name, m in groups.items()}


def covariance_stats(matches: Matches, model):
    """Per-match (result, statistics dict of numpy arrays) of the covariance step on `matches`."""
    import torch

    from momentba_plugin.covariance import covariance_statistics

    with torch.inference_mode():
        res = model.from_response(matches.response, matches.valid, return_entropy=True)
        st = covariance_statistics(res.Sigma)
    out = {k: v.numpy() for k, v in st.items()}
    out["entropy"] = res.entropy.numpy()
    return res, out


def save_histograms(stats: dict, label, path: Path, title: str) -> None:
    """One panel per statistic, one histogram per class (log10 for trace and anisotropy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    label = np.asarray(label)
    classes = [(k, n) for k, n in enumerate(CLASS_NAMES) if (label == k).any()] or [(None, "all")]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, s in zip(axes, STATISTICS):
        logscale = s != "entropy"
        for k, name in classes:
            v = stats[s] if k is None else stats[s][label == k]
            v = np.log10(np.maximum(v, 1e-12)) if logscale else v
            ax.hist(v, bins=40, histtype="step", density=True, label=f"{name} ({len(v)})")
        ax.set_xlabel(f"log10 {s}" + (" (px^2)" if s == "trace" else "") if logscale else f"{s} (nats)")
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def load_calibration(path) -> dict:
    """Covariance options {tau, sigma_w, eig_min, eig_max} (those present) of a `momentba calibrate`
    YAML (a VO config: frontend.options); ConfigError naming the file otherwise."""
    from momentba_plugin.errors import ConfigError
    from momentba_plugin.vo.config import load_config

    options = load_config(path).frontend.options
    if "tau" not in options:
        raise ConfigError(f"calibration {path}: expected frontend.options.tau (a YAML written by `momentba calibrate`)")
    return {k: options[k] for k in ("tau", "sigma_w", "eig_min", "eig_max") if k in options}


def run(args) -> int:
    import numpy as np

    from momentba_plugin.covariance import make_covariance
    from momentba_plugin.errors import ConfigError
    from momentba_plugin.io import load_sequence

    if args.max_frames < 2:
        raise ConfigError(f"--max-frames: expected an integer >= 2, got {args.max_frames}")
    options = {"sigma_w": args.sigma_w}
    if args.calibration:
        options.update(load_calibration(args.calibration))
    if args.tau is not None:
        options["tau"] = args.tau
    model = make_covariance(args.covariance, **options)
    seq = load_sequence(args.sequence)
    matches = collect_matches(seq, max_frames=args.max_frames, features=args.features, progress=not args.quiet)
    res, stats = covariance_stats(matches, model)
    table = statistics_by_class(stats, matches.label)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        mixed = int(np.count_nonzero(matches.label == MIXED))
        (out / "covstats.json").write_text(json.dumps({"settings": model.options(), "classes": table,
                                                       "mixed_excluded": mixed}, indent=2))
        save_histograms(stats, matches.label, out / "covstats_histograms.png",
                        f"{seq.name}: {len(matches)} NCC matches, tau={model.tau:g}, sigma_w={model.sigma_w:g}")
        log.info("wrote %s", out / "covstats_histograms.png")
    if args.json:
        print(json.dumps(table, indent=2))
        return 0
    print(f"{seq.name}: {len(matches)} matches over {args.max_frames - 1} pairs; {model.kind}, tau={model.tau:g}, "
          f"sigma_w={model.sigma_w:g} px (detector: goodFeaturesToTrack + gradient-energy maxima, a stand-in until the tracker exists)")
    print(f"{'class':<11} {'count':>6}  " + "  ".join(f"{s + ' median [q1, q3]':>28}" for s in STATISTICS))
    for name, row in table.items():
        cells = [f"{row[s]['median']:9.3g} [{row[s]['q1']:8.3g}, {row[s]['q3']:8.3g}]" if row["count"] else f"{'-':>28}"
                 for s in STATISTICS]
        print(f"{name:<11} {row['count']:>6}  " + "  ".join(f"{c:>28}" for c in cells))
    flagged = int(np.count_nonzero(res.flags.numpy() != 0))
    print(f"flagged matches (any CovFlag): {flagged} of {len(matches)}")
    if (matches.label == MIXED).any():
        print(f"left out: {int(np.count_nonzero(matches.label == MIXED))} keypoints whose 9x9 patch mixes texture classes")
    return 0
