"""Training pairs with exact correspondences.

`homography_pair`: two random homographic + photometric warps of one source image (procedural or a
synthetic render): image A, image B, and the map p_A -> p_B (exact). `render_pair`: crops of two
frames of one synthetic sequence, matched through the renderer's depth and poses
(geometry.correspondence.true_correspondences, occluded points removed): real 3-D parallax,
occlusions and the renderer's own noise and exposure changes.
All images float32 (H, W) in [0, 1]; points (u, v) pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from momentba_plugin.geometry.correspondence import true_correspondences


@dataclass
class Pair:
    """image_a, image_b: (H, W) float32; points_a (K, 2) and their exact matches points_b (K, 2)."""

    image_a: np.ndarray
    image_b: np.ndarray
    points_a: np.ndarray
    points_b: np.ndarray  #: NaN rows: no visible match (render pairs only; training drops them)


@dataclass
class View:
    """One rendered frame: grey float32 (H, W) in [0, 1], depth (H, W) metres (camera z), T_wc 4x4."""

    image: np.ndarray
    depth: np.ndarray
    T_wc: np.ndarray


def random_homography(rng, height, width, max_angle_deg=20.0, scale_range=(0.7, 1.4),
                      perspective=0.08, max_shift=24.0) -> np.ndarray:
    """A 3x3 homography about the image centre: rotation, scale, corner jitter (fraction of size), shift (px)."""
    c = np.array([width / 2.0, height / 2.0])
    a = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg))
    s = np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1])))
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float64) - c
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * s
    moved = corners @ R.T + rng.uniform(-perspective, perspective, (4, 2)) * [width, height]
    moved += c + rng.uniform(-max_shift, max_shift, 2)
    return cv2.getPerspectiveTransform((corners + c).astype(np.float32), moved.astype(np.float32)).astype(np.float64)


def apply_homography(H, pts):
    ph = np.c_[pts, np.ones(len(pts))] @ H.T
    return ph[:, :2] / ph[:, 2:3]


def photometric(rng, img):
    """Random gain, offset, gamma, blur and noise (independently per image)."""
    out = img * rng.uniform(0.6, 1.4) + rng.uniform(-0.2, 0.2)
    out = np.clip(out, 0, 1) ** rng.uniform(0.7, 1.4)
    if rng.uniform() < 0.3:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.5, 1.2)))
    out = out + rng.normal(0, rng.uniform(0, 0.03), out.shape)
    return np.clip(out, 0, 1).astype(np.float32)


def homography_pair(rng, source, out_shape, n_points, *, border=4) -> Pair:
    """Warp `source` twice (A mildly, B strongly) into `out_shape`; sample n_points visible matches."""
    h, w = out_shape
    sh, sw = source.shape
    # map the output frame onto the middle of the source, then warp
    to_src = np.array([[1, 0, (sw - w) / 2.0], [0, 1, (sh - h) / 2.0], [0, 0, 1]])
    H_a = random_homography(rng, h, w, 5.0, (0.9, 1.1), 0.02, 4.0)
    H_b = random_homography(rng, h, w)
    H_src_to_a = H_a @ np.linalg.inv(to_src)
    H_src_to_b = H_b @ np.linalg.inv(to_src)
    image_a = cv2.warpPerspective(source, H_src_to_a, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    image_b = cv2.warpPerspective(source, H_src_to_b, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    H_ab = H_src_to_b @ np.linalg.inv(H_src_to_a)
    pts_a = sample_points(rng, image_a, n_points, border)
    pts_b = apply_homography(H_ab, pts_a)
    return Pair(photometric(rng, image_a), photometric(rng, image_b), pts_a, pts_b)


def sample_points(rng, image, n_points, border):
    """Half at strong Shi-Tomasi corners (where the tracker is used), half uniformly at random."""
    h, w = image.shape
    score = cv2.cornerMinEigenVal(image, 5, 3)[border:h - border, border:w - border]
    flat = score.reshape(-1)
    n_corner = n_points // 2
    top = np.argpartition(-flat, min(len(flat) - 1, 20 * n_points))[: 20 * n_points]
    chosen = rng.choice(top, size=n_corner, replace=False)
    cu = chosen % score.shape[1] + border
    cv = chosen // score.shape[1] + border
    ru = rng.uniform(border, w - 1 - border, n_points - n_corner)
    rv = rng.uniform(border, h - 1 - border, n_points - n_corner)
    jitter = rng.uniform(-0.5, 0.5, (n_corner, 2))
    return np.r_[np.c_[cu, cv] + jitter, np.c_[ru, rv]]


def render_pair(rng, view_a: View, view_b: View, camera, out_shape, n_points, *, border=4) -> Pair:
    """Crops of two rendered views with their exact correspondences (depth + poses, occlusion removed).

    A random crop of `out_shape` (h, w) is cut from view A; n_points are sampled in it as in
    `homography_pair` (from 2 n_points candidates, visible ones first). The crop of view B is the same
    window moved by the median true image motion of those points (so most matches stay inside).
    points_b holds NaN where a point has no visible match (occluded, outside B or its crop, no depth).
    Photometric jitter as in `homography_pair` is added on top of the renderer's noise.
    """
    h, w = out_shape
    H, W = view_a.image.shape
    x0, y0 = int(rng.integers(0, W - w + 1)), int(rng.integers(0, H - h + 1))
    crop_a = view_a.image[y0:y0 + h, x0:x0 + w]
    cand = sample_points(rng, crop_a, 2 * n_points, border)
    uv_b, visible = true_correspondences(cand + [x0, y0], view_a.depth, view_a.T_wc, view_b.T_wc, camera,
                                         view_b.depth)
    perm = rng.permutation(len(cand))  # visible first, corner and random points mixed
    order = perm[np.argsort(~visible[perm], kind="stable")][:n_points]
    pts_a, uv_b, visible = cand[order], uv_b[order], visible[order]
    shift = np.rint(np.median(uv_b[visible] - pts_a[visible] - [x0, y0], axis=0)) if visible.any() else np.zeros(2)
    xb = int(np.clip(x0 + shift[0], 0, W - w))
    yb = int(np.clip(y0 + shift[1], 0, H - h))
    pts_b = np.where(visible[:, None], uv_b - [xb, yb], np.nan)
    crop_b = view_b.image[yb:yb + h, xb:xb + w]
    return Pair(photometric(rng, crop_a), photometric(rng, crop_b), pts_a, pts_b)
