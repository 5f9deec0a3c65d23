"""Ground-truth correspondences between two views from depth and poses (pinhole, undistorted).

A pixel u_a of view a with depth z (camera-frame z, metres) back-projects to
`P_a = z K^-1 (u, v, 1)`, moves to view b by `T_cb T_wc_a` with `T_cb = T_wc_b^-1`, and projects
to `u_b = K P_b / z_b`. Depth is read with the NEAREST pixel (rounded u_a), not bilinearly: a
bilinear read mixes foreground and background depths across an occlusion boundary and invents
3-D points that lie on neither surface. The depth read is that of the rounded pixel while the
point keeps the sub-pixel u_a, which is exact for pixel centres and within the depth change over
half a pixel elsewhere.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

from momentba_plugin.errors import GeometryError
from momentba_plugin.geometry.lie import se3_inverse


def _nearest(image: np.ndarray, uv: np.ndarray):
    """Values of `image` at the rounded pixel positions, and which positions fall inside it."""
    h, w = image.shape[:2]
    col = np.rint(uv[:, 0])
    row = np.rint(uv[:, 1])
    inside = np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
    values = np.zeros(len(uv), dtype=np.float64)
    values[inside] = image[row[inside].astype(np.int64), col[inside].astype(np.int64)]
    return values, inside


def true_correspondences(uv_a, depth_a, T_wc_a, T_wc_b, camera, depth_b=None,
                         occlusion_rel_tol: float = 0.02) -> Tuple[np.ndarray, np.ndarray]:
    """Where pixels of view a appear in view b.

    uv_a: (N, 2) pixels (u = column, v = row) of view a; depth_a: (H, W) metres (camera z, 0 or
    non-finite = invalid); T_wc_a, T_wc_b: 4x4 camera-to-world poses; camera: undistorted
    PinholeCamera (fx, fy, cx, cy, width, height) shared by both views; depth_b: optional (H, W)
    depth of view b for the occlusion test.

    Returns uv_b (N, 2) float64 and visible (N,) bool. uv_b is the projection wherever the point
    has valid depth in a and lies in front of camera b (also when it falls outside image b or is
    occluded), NaN where no projection exists. visible: valid depth in a,
    in front of camera b, inside image b (pixel centres in [-0.5, W - 0.5) x [-0.5, H - 0.5)),
    and, with depth_b, |z_b - depth_b(u_b)| <= occlusion_rel_tol * z_b at the nearest pixel.
    """
    if getattr(camera, "model", "none") != "none":
        raise GeometryError(f"true_correspondences: expected an undistorted pinhole camera, got model "
                            f"'{camera.model}' (undistort the images first)")
    uv_a = np.asarray(uv_a, dtype=np.float64)
    if uv_a.ndim != 2 or uv_a.shape[1] != 2:
        raise GeometryError(f"true_correspondences: uv_a must be (N, 2) pixels, got shape {uv_a.shape}")
    depth_a = np.asarray(depth_a)
    if depth_a.shape != (camera.height, camera.width):
        raise GeometryError(f"true_correspondences: depth_a has shape {depth_a.shape}, expected "
                            f"({camera.height}, {camera.width}) from the camera")
    if depth_b is not None and np.shape(depth_b) != depth_a.shape:
        raise GeometryError(f"true_correspondences: depth_b has shape {np.shape(depth_b)}, expected {depth_a.shape}")
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy

    z, inside_a = _nearest(depth_a, uv_a)
    valid = inside_a & np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    P_a = np.stack([(uv_a[:, 0] - cx) / fx * z, (uv_a[:, 1] - cy) / fy * z, z], axis=1)
    T_ba = se3_inverse(np.asarray(T_wc_b, float)) @ np.asarray(T_wc_a, float)
    P_b = P_a @ T_ba[:3, :3].T + T_ba[:3, 3]
    z_b = P_b[:, 2]
    front = valid & (z_b > 1e-9)
    safe = np.where(front, z_b, 1.0)
    uv_b = np.stack([fx * P_b[:, 0] / safe + cx, fy * P_b[:, 1] / safe + cy], axis=1)
    in_b = (uv_b[:, 0] >= -0.5) & (uv_b[:, 0] < camera.width - 0.5) & \
           (uv_b[:, 1] >= -0.5) & (uv_b[:, 1] < camera.height - 0.5)
    visible = front & in_b
    if depth_b is not None:
        seen, _ = _nearest(np.asarray(depth_b), np.where(visible[:, None], uv_b, -1.0))
        visible &= np.isfinite(seen) & (seen > 0) & (np.abs(z_b - seen) <= occlusion_rel_tol * z_b)
    uv_b[~front] = np.nan
    return uv_b, visible
