"""Keypoint selection from a score map: non-maximum suppression, thresholds, a border margin,
an optional mask, and a grid spread (as ORB-SLAM's per-cell distribution does) so that the N
selected points cover the image instead of piling up on the strongest texture.

`select_keypoints` works on any score map (Shi-Tomasi for the classical tracker, the network's
score head for the learned one, possibly at a lower resolution: pass `stride`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from momentba_plugin.errors import ConfigError


@dataclass(frozen=True)
class DetectorOptions:
    """num_features: N wanted; nms_radius: suppression radius (score-map px); border: margin (image px)
    where no keypoint is placed; rel_threshold: minimum score as a fraction of the map's maximum;
    abs_threshold: minimum score in the map's own units (makes a blank image give 0 keypoints)."""

    num_features: int = 1000
    nms_radius: int = 2
    border: int = 8
    rel_threshold: float = 0.01
    abs_threshold: float = 1e-6

    def __post_init__(self):
        if int(self.num_features) < 0:
            raise ConfigError(f"num_features: expected >= 0, got {self.num_features}")
        if int(self.nms_radius) < 0 or int(self.border) < 0:
            raise ConfigError(f"nms_radius/border: expected >= 0, got {self.nms_radius}/{self.border}")


def shi_tomasi_score(grey: np.ndarray, block_size: int = 5) -> np.ndarray:
    """Minimum eigenvalue of the local structure tensor (Shi-Tomasi), float32 (H, W); grey in [0, 1]."""
    return cv2.cornerMinEigenVal(grey, blockSize=block_size, ksize=3)


def select_keypoints(score: np.ndarray, image_shape, options: DetectorOptions, *, mask=None,
                     stride: int = 1, fill: np.ndarray | None = None) -> np.ndarray:
    """Pick up to `options.num_features` keypoints (K, 2) float64 (u, v) in image pixels.

    score: (h, w) map whose cell (j, i) is image pixel (stride*i, stride*j).
    image_shape: (H, W) of the image. mask: optional (H, W) bool, True where keypoints are allowed.
    Points are ranked within grid cells of about sqrt(H*W/N) px: every cell's best first, then every
    cell's second best, and so on (ties by score), so the spread is uniform where texture allows.
    fill: optional (H, W) full-resolution map (e.g. Shi-Tomasi, already zero below its own floor)
    whose maxima are used only in grid cells where `score` has no candidate, as ORB-SLAM lowers its
    FAST threshold in cells that found none; at equal rank a `score` point goes before a fill point.
    nms_radius is in image px (divided by stride, rounded up, on the score map).
    """
    H, W = int(image_shape[0]), int(image_shape[1])
    n_wanted = int(options.num_features)
    score = np.asarray(score, dtype=np.float32)
    if n_wanted == 0 or score.size == 0:
        return np.zeros((0, 2))
    u, v, s = _candidates(score, (H, W), options, mask, stride)
    is_fill = np.zeros(u.size, bool)
    if fill is not None:
        fill = np.asarray(fill, dtype=np.float32)
        if fill.shape != (H, W):
            raise ConfigError(f"fill: expected shape {(H, W)} (the image's), got {fill.shape}")
        fu, fv, fs = _candidates(fill, (H, W), options, mask, 1, relative=False)
        cell_of = _cell_ids(H, W, n_wanted)
        empty = ~np.isin(cell_of(fu, fv), cell_of(u, v))
        u, v, s = np.r_[u, fu[empty]], np.r_[v, fv[empty]], np.r_[s, fs[empty]]
        is_fill = np.r_[is_fill, np.ones(int(empty.sum()), bool)]
    if u.size == 0:
        return np.zeros((0, 2))
    order = _grid_spread_order(_cell_ids(H, W, n_wanted)(u, v), s, is_fill, n_wanted)
    return np.stack([u[order], v[order]], axis=1)


def _candidates(score, image_shape, options, mask, stride, relative=True):
    """(u, v, score) of the score map's local maxima above the thresholds (rel_threshold only where
    `relative`), inside the border and the mask; u, v in image px (float64)."""
    H, W = image_shape
    rel = options.rel_threshold if relative else 0.0
    threshold = max(options.abs_threshold, rel * float(score.max()))
    r = int(np.ceil(int(options.nms_radius) / stride))
    if r > 0:
        dilated = cv2.dilate(score, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        is_max = (score >= dilated) & (score > threshold)
    else:
        is_max = score > threshold
    rows, cols = np.nonzero(is_max)
    u = cols.astype(np.float64) * stride
    v = rows.astype(np.float64) * stride
    b = options.border
    keep = (u >= b) & (u <= W - 1 - b) & (v >= b) & (v <= H - 1 - b)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (H, W):
            raise ConfigError(f"mask: expected shape {(H, W)} (the image's), got {mask.shape}")
        inside = keep.copy()
        keep[inside] = mask[v[inside].astype(int), u[inside].astype(int)]
    return u[keep], v[keep], score[rows[keep], cols[keep]]


def _cell_ids(H, W, n_wanted):
    """Function (u, v) px -> grid cell index, cells of about sqrt(H*W/N) px (at least 4)."""
    cell = max(4.0, np.sqrt(H * W / max(n_wanted, 1)))
    n_cols = int(np.ceil(W / cell))
    return lambda u, v: (v // cell).astype(np.int64) * n_cols + (u // cell).astype(np.int64)


def _grid_spread_order(cell_id, s, is_fill, n_wanted):
    """Indices of the chosen points: rank within grid cell first, primary before fill second,
    score third."""
    by_cell = np.lexsort((-s, cell_id))  # within each cell, best score first
    sorted_cells = cell_id[by_cell]
    first = np.r_[0, np.flatnonzero(np.diff(sorted_cells)) + 1]
    counts = np.diff(np.r_[first, sorted_cells.size])
    rank_sorted = np.arange(sorted_cells.size) - np.repeat(first, counts)
    rank = np.empty_like(rank_sorted)
    rank[by_cell] = rank_sorted
    order = np.lexsort((-s, is_fill, rank))
    return order[:n_wanted]
