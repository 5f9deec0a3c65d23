"""Keypoint placement for pyslam's descriptor-matching SLAM path.

pyslam's SLAM path detects in every frame independently and matches by descriptors, so a
keypoint's image position is its measurement: its initializer accepts an essential-matrix inlier
at 0.0004 in normalised coordinates (0.28 px at f = 707 px, KITTI). The learned tracker's detector
scores a stride-2 grid, so its keypoints sit on even pixels: a quantisation of up to +-1 px (std
0.58 px per axis) where the ncc tracker's full-resolution Shi-Tomasi maxima have up to +-0.5 px
(std 0.29 px). `snap_to_texture_peaks` moves each keypoint to the strongest full-resolution
Shi-Tomasi response within +-radius px, which is where the ncc detector would have put it.
"""
from __future__ import annotations

import cv2
import numpy as np


def snap_to_texture_peaks(texture: np.ndarray, kps: np.ndarray, radius: int = 1) -> np.ndarray:
    """Keypoints (N, 2) px (u, v) moved to the maximum of ``texture`` (H, W) within +-radius px
    (a keypoint already on a local maximum stays); positions stay integer pixels inside the image."""
    kps = np.asarray(kps, dtype=np.float64).reshape(-1, 2)
    if len(kps) == 0 or radius <= 0:
        return kps.copy()
    H, W = texture.shape
    base = np.rint(kps).astype(np.int64)
    best = base.copy()
    best_score = texture[np.clip(base[:, 1], 0, H - 1), np.clip(base[:, 0], 0, W - 1)].astype(np.float64)
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            u, v = base[:, 0] + du, base[:, 1] + dv
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            score = np.full(len(kps), -np.inf)
            score[inside] = texture[v[inside], u[inside]]
            better = score > best_score
            best[better] = np.stack([u[better], v[better]], axis=1)
            best_score[better] = score[better]
    return best.astype(np.float64)


def free_of(shape: tuple, kps: np.ndarray, radius: float, mask=None) -> np.ndarray:
    """(H, W) bool: True away (more than ``radius`` px) from every keypoint (N, 2) and inside ``mask``
    (bool (H, W) or None); where new keypoints may be detected next to existing tracks."""
    free = np.full(shape, 255, np.uint8)
    r = max(int(np.ceil(radius)), 1)
    for u, v in np.rint(np.asarray(kps, dtype=np.float64).reshape(-1, 2)).astype(int):
        cv2.circle(free, (int(u), int(v)), r, 0, -1)
    free = free > 0
    return free if mask is None else free & mask
