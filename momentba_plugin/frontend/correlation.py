"""Correlation of reference descriptors with a descriptor map over per-keypoint search windows.

Map convention (METHOD_NOTES): the response of keypoint i has one cell per pixel of the image the
map is measured in; cell (x, y) of a (2R+1, 2R+1) map is the image position
`origin_i + (x - R, y - R)`, with `origin_i = rint(centre_i)`.

The descriptor map has stride s (cell (j, i) is image pixel (s*i, s*j)). Correlating with a bilinearly
interpolated descriptor equals bilinearly interpolating the correlation, so each window is correlated
at the map's own cells (about (2R/s + 2)^2 of them) and then interpolated to the 2R+1 image positions
per axis with two small matrix products. `make_windows` + `correlate` serve training (torch,
differentiable in both descriptor sets) and numpy; `correlate_windows` is the same computation for
inference, with the windows cut in one copy from a padded map (`windows.PaddedMap`) and the
interpolation weights looked up by the window's phase (they depend on origin mod stride only).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from momentba_plugin.frontend import fastcorr
from momentba_plugin.frontend.windows import PaddedMap


@dataclass
class Windows:
    """Where the windows of N keypoints fall on a descriptor map of shape (h, w).

    index: (N, c, c) int64 flat map cells; wy, wx: (N, S, c) float32 interpolation weights (S = 2R+1);
    valid: (N, S, S) bool, False where the image position lies outside the image; origin: (N, 2) int64.
    """

    index: np.ndarray
    wy: np.ndarray
    wx: np.ndarray
    valid: np.ndarray
    origin: np.ndarray


def make_windows(centres: np.ndarray, radius: int, stride: int, map_shape, image_shape, base=0) -> Windows:
    """Windows of half-size `radius` (image px) around rint(centres) (N, 2) (u, v) image px.

    base: flat-index offset per keypoint (N,) or scalar, to address map b of a stacked batch (b*h*w)."""
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    origin = np.rint(centres).astype(np.int64)
    h, w = int(map_shape[0]), int(map_shape[1])
    H, W = int(image_shape[0]), int(image_shape[1])
    offsets = np.arange(-radius, radius + 1)
    cells = int(np.ceil(2 * radius / stride)) + 2
    iy, wy, in_y = _axis_weights(origin[:, 1], offsets, stride, cells, h, H)
    ix, wx, in_x = _axis_weights(origin[:, 0], offsets, stride, cells, w, W)
    index = iy[:, :, None] * w + ix[:, None, :] + np.reshape(base, (-1, 1, 1))
    valid = in_y[:, :, None] & in_x[:, None, :]
    return Windows(index, wy, wx, valid, origin)


def _axis_weights(origin, offsets, stride, cells, map_len, image_len):
    """Per keypoint: the `cells` map indices covering origin+offsets, and (N, S, cells) linear weights."""
    pos = origin[:, None] + offsets[None, :]  # (N, S) image px
    start = np.floor((origin - offsets[-1]) / stride).astype(np.int64)  # first map cell, may be < 0
    q = pos / stride - start[:, None]  # (N, S) position in window cells, in [0, cells - 1)
    i0 = np.floor(q).astype(np.int64)
    frac = (q - i0).astype(np.float32)
    n, s = pos.shape
    weights = np.zeros((n, s, cells), np.float32)
    rows = np.arange(n)[:, None]
    cols = np.arange(s)[None, :]
    weights[rows, cols, i0] = 1.0 - frac
    weights[rows, cols, np.minimum(i0 + 1, cells - 1)] += frac
    index = np.clip(start[:, None] + np.arange(cells)[None, :], 0, map_len - 1)
    inside = (pos >= 0) & (pos <= image_len - 1)
    return index, weights, inside


def correlate(desc_flat, ref_desc, windows: Windows):
    """Response maps (N, S, S): dot products of ref_desc (N, D) with the descriptor map (h*w, D).

    numpy in -> numpy out; torch in -> torch out (differentiable)."""
    n, c = windows.index.shape[:2]
    if isinstance(desc_flat, torch.Tensor):
        index = torch.from_numpy(windows.index.reshape(-1))
        gathered = torch.index_select(desc_flat, 0, index).reshape(n, c * c, -1)
        coarse = torch.bmm(gathered, ref_desc[:, :, None]).reshape(n, c, c)
        wy, wx = torch.from_numpy(windows.wy), torch.from_numpy(windows.wx)
        return wy @ coarse @ wx.transpose(1, 2)
    gathered = np.take(desc_flat, windows.index.reshape(-1), axis=0).reshape(n, c * c, -1)
    coarse = np.matmul(gathered, ref_desc[:, :, None]).reshape(n, c, c)
    return windows.wy @ coarse @ windows.wx.transpose(0, 2, 1)


def correlate_windows(desc_map: PaddedMap, ref_desc: np.ndarray, centres, radius: int, stride: int, image_shape):
    """`correlate(desc, ref_desc, make_windows(centres, radius, stride, ...))` for inference.

    desc_map: PaddedMap(mode 'edge') of the descriptor map (h, w, D) float32; ref_desc (N, D) float32.
    Returns (response (N, S, S) float32, valid (N, S, S) bool), S = 2 radius + 1."""
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    n, d = ref_desc.shape
    origin = np.rint(centres).astype(np.int64)
    if fastcorr.available(radius):  # the same maps from the compiled kernel (frontend/_fastcorr.c)
        return fastcorr.descriptor_maps(desc_map.array, ref_desc, origin, radius, stride, image_shape)
    cells = int(np.ceil(2 * radius / stride)) + 2
    start = np.floor_divide(origin - radius, stride)  # (N, 2) first map cell (x, y), as in _axis_weights
    blocks = desc_map.windows(start, cells)  # (N, c, c, D)
    coarse = np.matmul(blocks.reshape(n, cells * cells, d), ref_desc[:, :, None]).reshape(n, cells, cells)
    offsets = np.arange(-radius, radius + 1)
    table = _axis_weights(np.arange(stride) + radius, offsets, stride, cells, 1, 1)[1]  # (stride, S, c) by phase
    phase = origin - radius - stride * start  # (N, 2) in [0, stride)
    resp = table[phase[:, 1]] @ coarse @ table[phase[:, 0]].transpose(0, 2, 1)
    H, W = int(image_shape[0]), int(image_shape[1])
    pos_x, pos_y = origin[:, 0:1] + offsets, origin[:, 1:2] + offsets
    in_x, in_y = (pos_x >= 0) & (pos_x <= W - 1), (pos_y >= 0) & (pos_y <= H - 1)
    return resp, in_y[:, :, None] & in_x[:, None, :]


def bilinear_sample(flat, points, stride: int, map_shape, base=0):
    """Bilinear samples (N, C) of a map stored as (h*w, C) (numpy or torch) at image points (N, 2).

    Points outside the map are clamped to its edge. base: flat-index offset, as in `make_windows`."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    h, w = int(map_shape[0]), int(map_shape[1])
    q = np.clip(points / stride, 0.0, [w - 1, h - 1])
    i0 = np.minimum(np.floor(q).astype(np.int64), [w - 2, h - 2]).clip(0)
    f = (q - i0).astype(np.float32)
    base = np.broadcast_to(np.asarray(base, dtype=np.int64), (len(points),))
    corner = base[:, None] + (i0[:, 1:2] + [0, 0, 1, 1]) * w + (i0[:, 0:1] + [0, 1, 0, 1])  # (N, 4)
    fx, fy = f[:, 0:1], f[:, 1:2]
    weight = np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    n = len(points)
    if isinstance(flat, torch.Tensor):
        values = torch.index_select(flat, 0, torch.from_numpy(corner.reshape(-1))).reshape(n, 4, -1)
        return (values * torch.from_numpy(weight)[:, :, None]).sum(1)
    values = np.take(flat, corner.reshape(-1), axis=0).reshape(n, 4, -1)
    return np.einsum("nkc,nk->nc", values, weight)

def sample_descriptors(desc_flat, points, stride: int, map_shape, base=0):
    """`bilinear_sample` of a descriptor map, re-normalised to unit length (N, D)."""
    out = bilinear_sample(desc_flat, points, stride, map_shape, base)
    if isinstance(out, torch.Tensor):
        return torch.nn.functional.normalize(out, dim=1)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
