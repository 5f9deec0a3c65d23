"""Training pairs with exact correspondences.

`homography_pair`: two random homographic + photometric warps of one source image (procedural, a
synthetic render or a real frame, `train.handheld`): image A, image B, and the map p_A -> p_B
(exact: `homography_views` warps any source, so the map is exact whatever the content). `render_pair`: crops of two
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
    H_ab: np.ndarray | None = None  #: 3x3 homography p_A -> p_B (homography pairs; None for render pairs)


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


def motion_blur(rng, img, max_length: float):
    """A linear motion blur of random length in [0, max_length] px and random direction, centred (the
    kernel's centroid is its middle, so the blur does not move the content: the truth stays exact)."""
    length = float(rng.uniform(0.0, max_length))
    angle = float(rng.uniform(0.0, np.pi))
    if length < 1.0:
        return img
    half = int(np.ceil(length / 2.0))
    size = 2 * half + 1
    kernel = np.zeros((size, size), np.float32)
    t = np.linspace(-length / 2.0, length / 2.0, max(2, int(np.ceil(4 * length))))
    for x, y in zip(half + t * np.cos(angle), half + t * np.sin(angle)):  # the line, bilinearly splatted
        x0, y0 = min(int(np.floor(x)), size - 2), min(int(np.floor(y)), size - 2)
        fx, fy = x - x0, y - y0
        kernel[y0:y0 + 2, x0:x0 + 2] += np.array([[(1 - fx) * (1 - fy), fx * (1 - fy)], [(1 - fx) * fy, fx * fy]],
                                                 np.float32)
    kernel /= kernel.sum()
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)


def photometric(rng, img):
    """Random gain, offset, gamma, blur and noise (independently per image)."""
    out = img * rng.uniform(0.6, 1.4) + rng.uniform(-0.2, 0.2)
    out = np.clip(out, 0, 1) ** rng.uniform(0.7, 1.4)
    if rng.uniform() < 0.3:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.5, 1.2)))
    out = out + rng.normal(0, rng.uniform(0, 0.03), out.shape)
    return np.clip(out, 0, 1).astype(np.float32)


def homography_views(rng, source, out_shape):
    """(image_a, image_b, H_ab): `source` (sh, sw[, channels]) warped twice (A mildly, B strongly)
    into `out_shape` (h, w) by bilinear interpolation, and the exact map p_A -> p_B (pixels)."""
    h, w = out_shape
    sh, sw = source.shape[:2]
    # map the output frame onto the middle of the source, then warp
    to_src = np.array([[1, 0, (sw - w) / 2.0], [0, 1, (sh - h) / 2.0], [0, 0, 1]])
    H_a = random_homography(rng, h, w, 5.0, (0.9, 1.1), 0.02, 4.0)
    H_b = random_homography(rng, h, w)
    H_src_to_a = H_a @ np.linalg.inv(to_src)
    H_src_to_b = H_b @ np.linalg.inv(to_src)
    image_a = cv2.warpPerspective(source, H_src_to_a, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    image_b = cv2.warpPerspective(source, H_src_to_b, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return image_a, image_b, H_src_to_b @ np.linalg.inv(H_src_to_a)


def homography_pair(rng, source, out_shape, n_points, *, border=4, augment=photometric) -> Pair:
    """`homography_views` of `source`; n_points sampled in A (`sample_points`) with their exact
    matches in B; augment(rng, image) applied to each image afterwards (default `photometric`)."""
    image_a, image_b, H_ab = homography_views(rng, source, out_shape)
    pts_a = sample_points(rng, image_a, n_points, border)
    pts_b = apply_homography(H_ab, pts_a)
    return Pair(augment(rng, image_a), augment(rng, image_b), pts_a, pts_b, H_ab)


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
