"""The VO's own tracker on frame pairs, with what the evaluation needs beside its output: the final
response maps with their valid cells, the true match from depth + poses where the sequence has them,
and the texture class of each keypoint where it has labels.

Used by `momentba covstats` (statistics per feature type), `momentba viz covariances` (ellipses on a
frame), the calibration figure (error vs predicted sigma) and `momentba calibrate` (tau fit).
"""
from __future__ import annotations

import numpy as np

#: class names by label value (synthetic labels: 0 flat, 1 corner-rich, 2 edge, 3 repetitive)
CLASS_NAMES = ("flat", "corner", "edge", "repetitive")
#: label of a keypoint whose patch mixes classes (-1: the sequence has no labels)
MIXED = -2
#: half-size (px) of the patch whose texture class a keypoint gets: the NCC patch (9x9)
LABEL_RADIUS = 4


def make_vo_tracker(config):
    """The front-end `VisualOdometry` builds from ``config.frontend`` (a VOConfig), and the covariance
    calibration the VO applies to its moments (`FrontendConfig.calibration_parameters`: None = as given)."""
    from momentba_plugin.frontend import make_frontend

    fe = config.frontend
    return make_frontend(fe.kind, fe.num_features, fe.covariance, **fe.options), fe.calibration_parameters()


def patch_label(labels, kp, radius: int = LABEL_RADIUS):
    """(N,) int8 class of the (2r+1)^2 patch around each keypoint kp (N, 2) (x, y px, rounded) in the
    label image (H, W): the label when the whole patch (clipped to the image) has one, MIXED otherwise.

    A patch that straddles two classes (typically a "flat" wall pixel next to a poster frame: a
    detector needs gradient, and on a flat surface it finds it only at such borders) is MIXED."""
    H, W = labels.shape
    r = np.rint(kp).astype(int)
    off = np.arange(-radius, radius + 1)
    ys = np.clip(r[:, 1, None] + off, 0, H - 1)
    xs = np.clip(r[:, 0, None] + off, 0, W - 1)
    patch = labels[ys[:, :, None], xs[:, None, :]]  # (N, K, K)
    centre = patch[:, radius, radius]
    pure = (patch == centre[:, None, None]).all((1, 2))
    return np.where(pure, centre, MIXED).astype(np.int8)


def track_samples(tracker, image_a, image_b, kps, truth=None, *, predicted=None, labels=None, source=""):
    """Samples of the tracker's tracks of kps (N, 2) px from image_a into image_b with true positions
    truth (N, 2) px in image_b (None: unknown, NaN): its final response maps (re-correlated at the map
    origins it used, so the valid cells are known), truth in map cells, and meta: tracker_valid (N,)
    bool, in_window (N,) bool (truth inside the search window), label (N,) int8 (-1 without labels),
    source (N,) str, tracker_mu (N, 2) the tracker's own match in map cells (for learned: after its
    sub-pixel refinement, which the map's own peak does not show; `calibration.sample_peaks` uses it),
    origin (N, 2) int64 image px of each map's centre cell."""
    from momentba_plugin.covariance.calibration import Samples

    res = tracker.track(image_a, image_b, kps, predicted)
    R = tracker.options.search_radius
    a, b = tracker.prepare(image_a), tracker.prepare(image_b)
    response, valid = tracker.backend.responses(a.features, b.features, 0, kps, res.origin, R)
    n = len(kps)
    truth = np.full((n, 2), np.nan) if truth is None else np.asarray(truth, dtype=np.float64)
    truth_cells = truth - res.origin + R
    with np.errstate(invalid="ignore"):
        in_window = (np.abs(truth_cells - R) <= R).all(1)
    meta = {"tracker_valid": res.valid.copy(),
            "in_window": in_window,
            "label": np.full(n, -1, np.int8) if labels is None else np.asarray(labels, np.int8),
            "source": np.full(n, source),
            "tracker_mu": np.asarray(res.kps, np.float64) - res.origin + R,
            "origin": np.asarray(res.origin, np.int64)}
    return Samples(response, valid, truth_cells, meta)


def pair_samples(sequence, tracker, ref: int, cur: int):
    """`track_samples` of the keypoints the tracker detects in frame `ref`, tracked into frame `cur`
    of `sequence` (zero-motion search centres, the tracker's coarse-to-fine search finds the motion),
    with true positions where the sequence has depth and ground-truth poses for both frames (keypoints
    without a visible true position then keep NaN truth) and texture labels where it has them.
    Returns (samples, ref Frame, cur Frame)."""
    from momentba_plugin.geometry.correspondence import true_correspondences

    a, b = sequence[ref], sequence[cur]
    kps = np.asarray(tracker.detect(a.image), np.float64).reshape(-1, 2)
    truth = None
    gt = sequence.groundtruth
    if a.depth is not None and gt is not None and np.isfinite(gt[ref]).all() and np.isfinite(gt[cur]).all() \
            and getattr(sequence.camera, "model", "none") == "none":
        uv, visible = true_correspondences(kps, a.depth, gt[ref], gt[cur], sequence.camera, depth_b=b.depth)
        truth = np.where(visible[:, None], uv, np.nan)
    labels = None if a.labels is None or not len(kps) else patch_label(a.labels, kps)
    return track_samples(tracker, a.image, b.image, kps, truth, labels=labels,
                         source=f"{sequence.name}:{ref}->{cur}"), a, b
