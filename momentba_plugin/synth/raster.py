"""Exact per-pixel ray/rectangle intersection for a pinhole camera (a z-buffer over planes).

A rectangle is `P(s, t) = p0 + s eu + t ev`, s in [0, width], t in [0, height] metres, with unit
axes eu (texture columns, to the viewer's right) and ev (texture rows, downwards). It is seen
from the side of its normal n = ev x eu only (back faces are culled).

For a plane, the map from pixel (u, v, 1) to (s, t, 1) is a homography: with the camera pose
`T_cw = (R, t)` and `G = K [R eu | R ev | R p0 + t]`, `G (s, t, 1)^T = z (u, v, 1)^T` where z is
the camera-frame depth, so `H = G^-1` gives `H (u, v, 1)^T = (s, t, 1)^T / z`. The third row
is the inverse depth, affine in (u, v): nearest hit = largest inverse depth. Pixel centres are at
integer (u, v).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Near clipping distance (m) for bounding boxes of rectangles that cross the camera plane.
Z_NEAR = 1e-3


@dataclass
class Rectangles:
    """Struct of arrays for P rectangles (world frame, metres)."""

    p0: np.ndarray       # (P, 3) corner at s = t = 0
    eu: np.ndarray       # (P, 3) unit column axis
    ev: np.ndarray       # (P, 3) unit row axis
    size: np.ndarray     # (P, 2) width (along eu), height (along ev)

    @property
    def normal(self) -> np.ndarray:
        """(P, 3) unit normal of the visible side."""
        return np.cross(self.ev, self.eu)

    def corners(self) -> np.ndarray:
        """(P, 4, 3) corners in order (0,0), (w,0), (w,h), (0,h)."""
        w = self.eu * self.size[:, :1]
        h = self.ev * self.size[:, 1:]
        return np.stack([self.p0, self.p0 + w, self.p0 + w + h, self.p0 + h], axis=1)


def plane_homographies(rects: Rectangles, T_cw: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(P, 3, 3) H with H (u, v, 1) = (s, t, 1) / z for each rectangle (float64)."""
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    G = np.stack([rects.eu @ R.T, rects.ev @ R.T, rects.p0 @ R.T + t], axis=2)  # columns
    G = K @ G
    det = np.linalg.det(G)
    H = np.zeros_like(G)
    ok = np.abs(det) > 1e-12
    H[ok] = np.linalg.inv(G[ok])  # a plane through the camera centre is seen edge-on: no pixels
    return H


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (k, 3) to z >= Z_NEAR."""
    out = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        a_in, b_in = a[2] >= Z_NEAR, b[2] >= Z_NEAR
        if a_in:
            out.append(a)
        if a_in != b_in:
            out.append(a + (b - a) * (Z_NEAR - a[2]) / (b[2] - a[2]))
    return np.array(out).reshape(-1, 3)


def screen_boxes(rects: Rectangles, T_cw: np.ndarray, K: np.ndarray, width: int, height: int):
    """Pixel bounding boxes (x0, y0, x1, y1), inclusive-exclusive, of the front-facing rectangles
    that may cover pixels; a list of (index, box)."""
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    centre = -R.T @ t
    facing = np.einsum("pi,pi->p", rects.normal, centre - rects.p0) > 0
    corners = rects.corners() @ R.T + t  # (P, 4, 3) camera frame
    boxes = []
    for k in np.flatnonzero(facing):
        poly = corners[k]
        if (poly[:, 2] < Z_NEAR).any():
            poly = _clip_near(poly)
            if len(poly) == 0:
                continue
        uv = (poly @ K.T)[:, :2] / poly[:, 2:3]
        x0 = max(int(np.floor(uv[:, 0].min())), 0)
        y0 = max(int(np.floor(uv[:, 1].min())), 0)
        x1 = min(int(np.ceil(uv[:, 0].max())) + 1, width)
        y1 = min(int(np.ceil(uv[:, 1].max())) + 1, height)
        if x0 < x1 and y0 < y1:
            boxes.append((int(k), (x0, y0, x1, y1)))
    return boxes


def nearest_surface(rects: Rectangles, H: np.ndarray, T_cw: np.ndarray, K: np.ndarray,
                    width: int, height: int) -> np.ndarray:
    """(height, width) int32 index of the nearest rectangle hit by each pixel's ray, -1 for none.

    Inside test without division: for inverse depth w > 0, s = s'/w in [0, width] iff
    0 <= s' <= width * w (same for t)."""
    Hf = H.astype(np.float32)
    size = rects.size.astype(np.float32)
    inv_depth = np.zeros((height, width), np.float32)
    index = np.full((height, width), -1, np.int32)
    for k, (x0, y0, x1, y1) in screen_boxes(rects, T_cw, K, width, height):
        u = np.arange(x0, x1, dtype=np.float32)[None, :]
        v = np.arange(y0, y1, dtype=np.float32)[:, None]
        h = Hf[k]
        w = h[2, 0] * u + (h[2, 1] * v + h[2, 2])
        s = h[0, 0] * u + (h[0, 1] * v + h[0, 2])
        t = h[1, 0] * u + (h[1, 1] * v + h[1, 2])
        zb = inv_depth[y0:y1, x0:x1]
        hit = (w > zb) & (s >= 0) & (t >= 0) & (s <= size[k, 0] * w) & (t <= size[k, 1] * w)
        np.copyto(zb, w, where=hit)
        np.copyto(index[y0:y1, x0:x1], np.int32(k), where=hit)
    return index
