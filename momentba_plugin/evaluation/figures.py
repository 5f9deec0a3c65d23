"""The evaluation's figures (matplotlib, Agg canvas: no display, no pyplot state), each written to a PNG.

- `plot_trajectories` / `trajectory_figure`: ground truth and the methods' trajectories, each
  Sim(3)-aligned to the ground truth (`metrics.align_trajectory`, Umeyama), in the top view: the
  plane of the two axes along which the ground truth extends most (the paper's TartanAir figure).
- `plot_r_rel_per_frame` / `r_rel_figure`: the rotation part of the RPE (delta = 1 trajectory row,
  Sim(3)-aligned, as the tables) per frame, deg.
- `plot_covariance_ellipses`: 95 % ellipses (chi² 2 dof = 5.991) of the match covariances drawn on
  the frame they were measured in, scaled by a stated factor so that they are visible, coloured by
  texture class (synthetic labels) or by anisotropy λmax/λmin (the paper's EuRoC figure).
- `plot_calibration`: predicted sigma against the RMS error of the matches with that sigma (bins of
  equal count), with the line y = x a calibrated covariance follows.
- `plot_feature_histograms`: histograms of the per-feature-type covariance statistics.
- `plot_training_curve`: a `momentba train descriptors` log (training_log.txt) as its curves: the
  loss terms, and the shares of argmax within 1 and 3 px of the truth, against the step.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

#: chi² quantile of 2 dof at 95 %: the ellipse x^T Σ^-1 x = 5.991 holds 95 % of N(0, Σ)
ELLIPSE_CHI2 = 5.991
#: colours of the texture classes (synthetic labels 0..3) and of mixed patches
CLASS_COLOURS = {"flat": "#9e9e9e", "corner": "#e41a1c", "edge": "#377eb8", "repetitive": "#4daf4a",
                 "mixed": "#ffb000"}


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path, dpi: int = 110) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


# --- trajectories ---------------------------------------------------------------------------------
AXIS_NAMES = "xyz"


def top_view_axes(positions) -> tuple[int, int]:
    """The two coordinate axes (indices, ascending) along which `positions` (N, 3) extend most."""
    extent = np.ptp(np.asarray(positions, float).reshape(-1, 3), axis=0)
    return tuple(sorted(np.argsort(-extent, kind="stable")[:2].tolist()))


def aligned_estimate(gt, T, idx):
    """(aligned T_wc (M', 4, 4), frame indices (M',), scale) of the estimate T (M, 4, 4) at sequence
    frames idx (M,), Sim(3)-aligned to the ground truth gt (N, 4, 4) on the frames where gt is finite;
    None when fewer than 3 such frames (no unique alignment)."""
    from momentba_plugin.errors import DatasetError
    from momentba_plugin.metrics import align_trajectory

    idx = np.asarray(idx, int)
    ok = np.isfinite(gt[idx].reshape(len(idx), -1)).all(1) if len(idx) else np.zeros(0, bool)
    if ok.sum() < 3:
        return None
    try:
        aligned, _, _, s = align_trajectory(gt[idx[ok]], T[ok], "sim3")
    except DatasetError:  # degenerate (e.g. a standing camera)
        return None
    return aligned, idx[ok], s


def plot_trajectories(gt, estimates, path, title: str = "") -> Path:
    """Top view of the ground truth gt (N, 4, 4) T_wc and of each estimate (label, T_wc (M, 4, 4),
    frame indices (M,)), Sim(3)-aligned to it; an estimate with fewer than 3 poses that have ground
    truth is named in the legend as not drawn."""
    gt = np.asarray(gt, float)
    finite = np.isfinite(gt.reshape(len(gt), -1)).all(1)
    a, b = top_view_axes(gt[finite, :3, 3])
    fig = _figure(6.4, 5.6)
    ax = fig.add_subplot(1, 1, 1)
    p = gt[finite, :3, 3]
    ax.plot(p[:, a], p[:, b], color="black", lw=2.0, label="ground truth")
    ax.plot(p[:1, a], p[:1, b], "o", color="black", ms=5, label="start")
    for label, T, idx in estimates:
        got = aligned_estimate(gt, np.asarray(T, float), idx)
        if got is None:
            ax.plot([], [], " ", label=f"{label}: < 3 poses, not drawn")
            continue
        aligned, frames, s = got
        q = aligned[:, :3, 3]
        ax.plot(q[:, a], q[:, b], lw=1.3, label=f"{label} ({len(frames)}/{len(gt)} frames)")
    ax.set_xlabel(f"{AXIS_NAMES[a]} (m, ground-truth frame)")
    ax.set_ylabel(f"{AXIS_NAMES[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(title or "trajectories, Sim(3)-aligned, top view", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _run_trajectories(runs):
    """([(label, T_wc, frame indices)], the most frames any run covered (run.json frames_total)) of
    runs [(label, run folder)]."""
    from momentba_plugin.vo.evaluation import load_run

    out, covered = [], 0
    for label, run_dir in runs:
        data, T, idx = load_run(run_dir)
        out.append((label, T, idx))
        covered = max(covered, int(data.get("frames_total", 0)))
    return out, covered


def trajectory_figure(sequence, runs, path, title: str | None = None) -> Path:
    """`plot_trajectories` of runs [(label, run folder with trajectory.txt and run.json)] of a
    sequence with ground truth (DatasetError otherwise); the ground truth is drawn over the frames
    the runs covered (a run with --max-frames N: the first N)."""
    from momentba_plugin.errors import DatasetError

    if sequence.groundtruth is None:
        raise DatasetError(f"sequence '{sequence.name}': no ground truth to draw the trajectories against")
    estimates, covered = _run_trajectories(runs)
    gt = sequence.groundtruth[:covered] if covered else sequence.groundtruth
    return plot_trajectories(gt, estimates, path,
                             title if title is not None else f"{sequence.name}: Sim(3)-aligned, top view")


# --- r_rel per frame ------------------------------------------------------------------------------
def r_rel_series(gt, T, idx):
    """(frames (P,), r_rel deg (P,)) of an estimate T (M, 4, 4) at frames idx against gt (N, 4, 4): the
    RPE pairs of consecutive trajectory rows with ground truth (as `vo.evaluation.evaluate_run`),
    each placed at the later frame of its pair; empty when fewer than 3 such rows."""
    from momentba_plugin.metrics import rpe_pairs

    idx = np.asarray(idx, int)
    ok = np.isfinite(gt[idx].reshape(len(idx), -1)).all(1) if len(idx) else np.zeros(0, bool)
    if ok.sum() < 3:
        return np.zeros(0, int), np.zeros(0)
    pairs = rpe_pairs(gt[idx[ok]], np.asarray(T, float)[ok], 1, "sim3")
    return idx[ok][pairs["j"]], np.rad2deg(pairs["r_err"])


def plot_r_rel_per_frame(gt, estimates, path, title: str = "") -> Path:
    """r_rel (deg) per frame of each estimate (label, T_wc (M, 4, 4), frame indices (M,)) against gt."""
    fig = _figure(7.2, 3.2)
    ax = fig.add_subplot(1, 1, 1)
    for label, T, idx in estimates:
        frames, r = r_rel_series(np.asarray(gt, float), T, idx)
        mean = f", mean {r.mean():.3g}" if len(r) else ", too few poses"
        ax.plot(frames, r, lw=1.0, marker=".", ms=3, label=f"{label}{mean}")
    ax.set_xlabel("frame")
    ax.set_ylabel("r_rel (deg/frame)")
    ax.set_yscale("symlog", linthresh=0.01)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title or "rotation error per frame (RPE, delta 1, Sim(3))", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def r_rel_figure(sequence, runs, path, title: str | None = None) -> Path:
    """`plot_r_rel_per_frame` of runs [(label, run folder)] of a sequence with ground truth."""
    from momentba_plugin.errors import DatasetError

    if sequence.groundtruth is None:
        raise DatasetError(f"sequence '{sequence.name}': no ground truth for r_rel per frame")
    return plot_r_rel_per_frame(sequence.groundtruth, _run_trajectories(runs)[0], path,
                                title if title is not None else f"{sequence.name}: r_rel per frame")


# --- covariance ellipses --------------------------------------------------------------------------
def ellipse_axes(cov):
    """(major, minor semi-axes (N,) px, angle of the major axis (N,) deg from +x towards +y) of the 95 %
    ellipses of covariances cov (N, 2, 2) px²."""
    w, V = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    w = np.maximum(w, 0.0)
    major, minor = np.sqrt(ELLIPSE_CHI2 * w[:, 1]), np.sqrt(ELLIPSE_CHI2 * w[:, 0])
    angle = np.degrees(np.arctan2(V[:, 1, 1], V[:, 0, 1]))
    return major, minor, angle


def visible_scale(cov, image_width: int) -> float:
    """A round drawing factor (1, 2, 5, 10, 20, ...) that makes the median 95 % major semi-axis at
    least 0.6 % of the image width (4 px at 640; at least 1: ellipses are never drawn smaller than
    they are)."""
    major, _, _ = ellipse_axes(np.asarray(cov, float))
    med = float(np.median(major)) if len(major) else 1.0
    need = max(1.0, 0.006 * image_width / max(med, 1e-6))
    for k in range(8):
        for m in (1, 2, 5):
            if m * 10 ** k >= need:
                return float(m * 10 ** k)
    return 1e8


def plot_covariance_ellipses(image, kps, cov, path, *, scale: float, labels=None, title: str = "") -> Path:
    """95 % ellipses of cov (N, 2, 2) px² centred on kps (N, 2) px (u, v) over `image` (grey or RGB),
    semi-axes multiplied by `scale` (stated in the legend). Colours: by texture class where `labels`
    (N,) int (synthetic classes 0..3, tracker_samples.MIXED) has any class, else by log10 anisotropy."""
    from matplotlib.collections import EllipseCollection
    from matplotlib.lines import Line2D

    from momentba_plugin.evaluation.tracker_samples import CLASS_NAMES, MIXED

    img = np.asarray(image)
    H, W = img.shape[:2]
    kps, cov = np.asarray(kps, float).reshape(-1, 2), np.asarray(cov, float).reshape(-1, 2, 2)
    major, minor, angle = ellipse_axes(cov)
    fig = _figure(9.0, 9.0 * H / W + 0.4)
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(img, cmap="gray", vmin=0, vmax=255 if img.dtype == np.uint8 else None, interpolation="nearest")
    by_class = labels is not None and (np.asarray(labels) >= 0).any()
    common = dict(units="xy", offsets=kps, offset_transform=ax.transData, facecolors="none", linewidths=0.8)
    handles = []
    if by_class:
        labels = np.asarray(labels)
        names = {k: n for k, n in enumerate(CLASS_NAMES)} | {MIXED: "mixed"}
        colours = [CLASS_COLOURS[names.get(int(k), "mixed")] for k in labels]
        ax.add_collection(EllipseCollection(2 * scale * major, 2 * scale * minor, angle, edgecolors=colours, **common))
        for k, name in names.items():
            if (labels == k).any():
                handles.append(Line2D([], [], color=CLASS_COLOURS[name], label=f"{name} ({int((labels == k).sum())})"))
    else:
        from matplotlib import colormaps
        from matplotlib.colors import Normalize

        ratio = np.log10(np.maximum(major / np.maximum(minor, 1e-12), 1.0) ** 2)  # log10 λmax/λmin
        norm = Normalize(0.0, max(1.0, float(np.percentile(ratio, 95)) if len(ratio) else 1.0))
        cmap = colormaps["plasma"]
        coll = EllipseCollection(2 * scale * major, 2 * scale * minor, angle, edgecolors=cmap(norm(ratio)), **common)
        ax.add_collection(coll)
        coll.set_array(None)
        from matplotlib.cm import ScalarMappable

        fig.colorbar(ScalarMappable(norm, cmap), ax=ax, fraction=0.03, pad=0.01, label="log10 λmax/λmin")
    ax.plot(kps[:, 0], kps[:, 1], ",", color="yellow")
    handles.append(Line2D([], [], color="none", label=f"95 % ellipses × {scale:g}"))
    ax.legend(handles=handles, fontsize=7, loc="upper right", framealpha=0.8)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


# --- calibration ----------------------------------------------------------------------------------
def calibration_bins(cov, error, bins: int = 10) -> dict:
    """Binned calibration of matches with covariances cov (M, 2, 2) px² and errors error (M, 2) px
    (rows with a non-finite error are left out): predicted sigma = sqrt(tr Σ / 2) (px per axis), bins
    of equal count by it; per bin the median predicted sigma, the RMS error per axis sqrt(mean |e|² / 2)
    (px) and the count. A calibrated covariance gives rms = sigma (E|e|² = tr Σ)."""
    cov, error = np.asarray(cov, float), np.asarray(error, float)
    ok = np.isfinite(error).all(1)
    sigma = np.sqrt(np.trace(cov[ok], axis1=1, axis2=2) / 2)
    e2 = (error[ok] ** 2).sum(1)
    order = np.argsort(sigma, kind="stable")
    groups = [g for g in np.array_split(order, min(int(bins), len(order))) if len(g)] if len(order) else []
    return {"sigma": np.array([np.median(sigma[g]) for g in groups]),
            "rms": np.array([np.sqrt(e2[g].mean() / 2) for g in groups]),
            "count": np.array([len(g) for g in groups], int)}


def plot_calibration(series, path, title: str = "", bins: int = 10) -> Path:
    """Error vs predicted sigma of each series (label, cov (M, 2, 2) px², error (M, 2) px), log-log,
    with y = x."""
    fig = _figure(5.2, 4.6)
    ax = fig.add_subplot(1, 1, 1)
    lo, hi = np.inf, 0.0
    for label, cov, error in series:
        b = calibration_bins(cov, error, bins)
        if not len(b["sigma"]):
            continue
        ax.plot(b["sigma"], b["rms"], "o-", ms=4, label=f"{label} ({int(b['count'].sum())} matches)")
        vals = np.concatenate([b["sigma"], b["rms"]])
        vals = vals[vals > 0]
        if len(vals):
            lo, hi = min(lo, vals.min()), max(hi, vals.max())
    if hi > 0:
        line = np.array([lo / 1.5, hi * 1.5])
        ax.plot(line, line, "k--", lw=1, label="y = x (calibrated)")
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel("predicted σ = sqrt(tr Σ / 2) (px, bin median)")
    ax.set_ylabel("RMS error per axis (px)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    ax.set_title(title or "error vs predicted σ", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


# --- covariance statistics per feature type -------------------------------------------------------
def plot_feature_histograms(samples, path, title: str = "") -> Path:
    """One panel per statistic (tr Σ px², λmax/λmin, H(P) nats; log10 for the first two), one
    histogram per feature type, of a `feature_statistics.FeatureSamples`."""
    from momentba_plugin.evaluation.feature_statistics import class_groups

    panels = (("trace", "log10 tr Σ (px²)", True), ("anisotropy", "log10 λmax/λmin", True),
              ("entropy", "H(P) (nats)", False))
    fig = _figure(13.0, 3.6)
    groups = {n: m for n, m in class_groups(samples.label).items() if m.any()}
    for i, (s, xlabel, logscale) in enumerate(panels):
        ax = fig.add_subplot(1, 3, i + 1)
        for name, m in groups.items():
            v = samples.stats[s][m]
            v = np.log10(np.maximum(v, 1e-12)) if logscale else v
            ax.hist(v, bins=40, histtype="step", density=True, color=CLASS_COLOURS.get(name),
                    label=f"{name} ({len(v)})")
        ax.set_xlabel(xlabel)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def read_training_log(path) -> dict:
    """The columns of a training_log.txt as {name: (rows,) float array}, named by its last
    '# step ...' header line (older logs have fewer columns). A log without that header or with a
    row of another length is a ConfigError naming the file."""
    from momentba_plugin.errors import ConfigError

    names, rows = None, []
    for line in Path(path).read_text().splitlines():
        if line.startswith("# step "):
            names = line[2:].split()
        elif line.strip() and not line.startswith("#"):
            rows.append([float(x) for x in line.split()])
    if names is None:
        raise ConfigError(f"{path}: no '# step ...' header line; not a `momentba train descriptors` log")
    if any(len(r) != len(names) for r in rows):
        raise ConfigError(f"{path}: a row does not have the header's {len(names)} columns ({' '.join(names)})")
    table = np.array(rows, dtype=float).reshape(-1, len(names))
    return {name: table[:, k] for k, name in enumerate(names)}


def plot_training_curve(log_path, path, title: str = "") -> Path:
    """training_log.txt (`read_training_log`) drawn to `path`: loss, cross-entropy and moment NLL
    (left), the shares of the argmax within 1 and 3 px (right), per logged step (each row is the
    mean over the steps since the previous row)."""
    log = read_training_log(log_path)
    fig = _figure(10, 3.6)
    left, right = fig.subplots(1, 2)
    for name, label in (("loss", "loss"), ("ce", "cross-entropy"), ("nll", "moment NLL"), ("bce", "score BCE")):
        if name in log:
            left.plot(log["step"], log[name], label=label)
    left.set_xlabel("step")
    left.set_ylabel("loss term")
    left.legend(fontsize=8)
    for name, label in (("acc1", "argmax within 1 px"), ("acc3", "argmax within 3 px")):
        if name in log:
            right.plot(log["step"], log[name], label=label)
    right.set_xlabel("step")
    right.set_ylabel("share of points")
    right.set_ylim(0, 1)
    right.legend(fontsize=8)
    minutes = f", {log['elapsed_s'][-1] / 60:.0f} min" if "elapsed_s" in log and len(log["step"]) else ""
    fig.suptitle(title or f"{Path(log_path).name}: {int(log['step'][-1]) if len(log['step']) else 0} steps{minutes}")
    fig.tight_layout()
    return _save(fig, path)
