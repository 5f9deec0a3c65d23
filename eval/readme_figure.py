"""The README's figure: moment covariances of one frame-to-frame step, drawn as ellipses on the frame.

    .venv/bin/python eval/readme_figure.py [--sequence synthetic:office:2:0] [--tracker learned]
                                           [--out docs/figures/covariance_ellipses.png]

Keypoints of frame 0 are tracked into frame 1 by `SimilarityTracker`; each valid match's 2x2
covariance (px², current image) is drawn as its 2-sigma ellipse, magnified by ``--scale`` so that
sub-pixel ellipses are visible, and coloured by the texture class under the keypoint where the
sequence has labels (synthetic scenes: corner, edge, repetitive, flat), else by its axis ratio.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

#: texture label (momentba_plugin.synth) -> (name, colour)
CLASSES = {1: ("corner", "tab:green"), 2: ("edge", "tab:orange"), 3: ("repetitive", "tab:purple"), 0: ("flat", "tab:grey")}


def ellipse_outline(cov: np.ndarray, centre: np.ndarray, scale: float, points: int = 40) -> np.ndarray:
    """(points, 2) outline of the 2-sigma ellipse of ``cov`` (px²) about ``centre``, magnified by ``scale``."""
    vals, vecs = np.linalg.eigh(cov)
    t = np.linspace(0.0, 2.0 * np.pi, points)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    return centre + scale * 2.0 * (circle * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T


def draw(image, kps, covs, labels, out, scale: float, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(w / 100, h / 100), dpi=100)
    ax.imshow(image, cmap="gray", vmin=0, vmax=255)
    for cls, (name, colour) in CLASSES.items():
        sel = np.flatnonzero(labels == cls) if labels is not None else (np.arange(len(kps)) if cls == 1 else [])
        for i in sel:
            xy = ellipse_outline(covs[i], kps[i], scale)
            ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=0.8)
        if len(sel) and labels is not None:
            ax.plot([], [], color=colour, label=f"{name} ({len(sel)})")
    if labels is not None:
        ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    ax.set_title(title, fontsize=8)
    ax.set_axis_off()
    fig.tight_layout(pad=0.1)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", default="synthetic:office:2:0", help="any SEQUENCE momentba reads")
    ap.add_argument("--tracker", default="learned", choices=["learned", "ncc"])
    ap.add_argument("--features", type=int, default=300)
    ap.add_argument("--scale", type=float, default=3.0, help="ellipse magnification (default 3)")
    ap.add_argument("--out", default="docs/figures/covariance_ellipses.png")
    args = ap.parse_args(argv)

    from pathlib import Path

    from momentba_plugin import SimilarityTracker, load_sequence

    seq = load_sequence(args.sequence)
    f0, f1 = seq[0], seq[1]
    tracker = SimilarityTracker(args.tracker, num_features=args.features)
    res = tracker.track(f0.image, f1.image, tracker.detect(f0.image))
    kps, covs = res.kps[res.valid], res.cov[res.valid]
    labels = None
    if f1.labels is not None:
        px = np.clip(np.round(kps).astype(int), 0, [f1.labels.shape[1] - 1, f1.labels.shape[0] - 1])
        labels = f1.labels[px[:, 1], px[:, 0]]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    title = (f"{args.sequence}, frame 0 -> 1, {args.tracker} tracker: 2-sigma ellipses x{args.scale:g} "
             f"of {len(kps)} valid matches")
    draw(f1.image, kps, covs, labels, args.out, args.scale, title)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
