"""Zero-mean normalised cross-correlation (NCC) response maps, batched over keypoints.

Map convention (METHOD_NOTES): the map of keypoint i has (2R+1)^2 cells, one per pixel of the
current image; cell (x, y) is the image position origin_i + (x - R, y - R), origin_i = rint(centre_i)
(see `response_origin`). The value of a cell is the NCC of the reference patch (side 2p+1, sampled
bilinearly at the sub-pixel reference point) with the current-image patch centred on that position:

    NCC = sum (T - mean T)(I - mean I) / sqrt(sum (T - mean T)^2 * sum (I - mean I)^2)   in [-1, 1]

(OpenCV's TM_CCOEFF_NORMED). All N maps come from one gather of the (2R+2p+1)^2 search regions, one
depthwise convolution (each region with its own template) and two box sums; no loop over keypoints.
A cell whose patch leaves the current image is invalid (valid = False, value 0); a reference patch
that leaves the reference image makes the whole map invalid; a textureless patch or window gives 0
(a flat map, which the covariance step flags FLAT).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.image import to_grey_float32

#: patch energy (intensity^2 in [0, 1] units, summed over the patch) below which a patch counts as textureless
_MIN_ENERGY = 1e-10


def response_origin(centres, search_radius: int = 20) -> np.ndarray:
    """Image position (x, y) of map cell (0, 0) for search centres (N, 2): rint(centre) - R (int64)."""
    return np.rint(np.asarray(centres, dtype=np.float64)).astype(np.int64) - int(search_radius)


def _points(name: str, pts, n: int | None = None) -> np.ndarray:
    arr = np.asarray(pts, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or (n is not None and arr.shape[0] != n):
        want = f"({n}, 2)" if n is not None else "(N, 2)"
        raise ConfigError(f"{name}: expected shape {want} (x = column, y = row, px), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ConfigError(f"{name}: contains NaN or infinite coordinates")
    return arr


def sample_patches(image: torch.Tensor, points: np.ndarray, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear (N, 2r+1, 2r+1) patches of image (H, W) around sub-pixel points (N, 2); and inside (N,)
    (every sample lies within [0, W-1] x [0, H-1])."""
    H, W = image.shape
    k = np.arange(-radius, radius + 1, dtype=np.float64)
    inside = (points[:, 0] - radius >= 0) & (points[:, 0] + radius <= W - 1) & (points[:, 1] - radius >= 0) & (points[:, 1] + radius <= H - 1)
    x0f, y0f = np.floor(points[:, 0]), np.floor(points[:, 1])
    fx = torch.from_numpy((points[:, 0] - x0f).astype(np.float32))[:, None, None]
    fy = torch.from_numpy((points[:, 1] - y0f).astype(np.float32))[:, None, None]
    xs = (x0f[:, None] + k[None, :]).astype(np.int64)  # (N, K)
    ys = (y0f[:, None] + k[None, :]).astype(np.int64)
    x0 = torch.from_numpy(np.clip(xs, 0, W - 1))[:, None, :]
    x1 = torch.from_numpy(np.clip(xs + 1, 0, W - 1))[:, None, :]
    y0 = torch.from_numpy(np.clip(ys, 0, H - 1))[:, :, None]
    y1 = torch.from_numpy(np.clip(ys + 1, 0, H - 1))[:, :, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy, torch.from_numpy(inside)


def box_sums(x: torch.Tensor, k: int) -> torch.Tensor:
    """Sums over every k x k window of maps x (N, h, w) -> (N, h-k+1, w-k+1), by an integral image
    (use float64 input: the corner differences cancel)."""
    ii = F.pad(x.cumsum(1).cumsum(2), (1, 0, 1, 0))
    return ii[:, k:, k:] - ii[:, :-k, k:] - ii[:, k:, :-k] + ii[:, :-k, :-k]


def ncc_response_maps(ref_image, cur_image, ref_points, centres, patch_radius: int = 4, search_radius: int = 20):
    """NCC response maps of N reference points over search windows of the current image.

    ref_image, cur_image: (H, W) or (H, W, C) numpy images (any dtype `to_grey_float32` accepts; the
    two may differ in size). ref_points: (N, 2) sub-pixel (x, y) px in the reference image. centres:
    (N, 2) search centres (predictions) in the current image, rounded with rint. patch_radius p: the
    patch is (2p+1)^2 (4 -> 9x9). search_radius R: the map is (2R+1)^2 (20 -> 41x41).

    Returns (response (N, 2R+1, 2R+1) float32 torch in [-1, 1], valid (N, 2R+1, 2R+1) bool torch).
    """
    p, R = int(patch_radius), int(search_radius)
    if p < 1 or p != patch_radius:
        raise ConfigError(f"patch_radius: expected an integer >= 1 (pixels), got {patch_radius!r}")
    if R < 1 or R != search_radius:
        raise ConfigError(f"search_radius: expected an integer >= 1 (pixels), got {search_radius!r}")
    ref = torch.from_numpy(to_grey_float32(ref_image, "ref_image"))
    cur = torch.from_numpy(to_grey_float32(cur_image, "cur_image"))
    pts = _points("ref_points", ref_points)
    n = pts.shape[0]
    ctr = _points("centres", centres, n)
    S, K = 2 * R + 1, 2 * p + 1
    if n == 0:
        return torch.zeros(0, S, S), torch.zeros(0, S, S, dtype=torch.bool)

    # Templates: zero-mean, unit norm (textureless -> all zero, so the whole map is 0).
    tmpl, ref_inside = sample_patches(ref, pts, p)
    tmpl = tmpl - tmpl.mean((1, 2), keepdim=True)
    energy = (tmpl * tmpl).sum((1, 2))
    textured = energy > _MIN_ENERGY
    tmpl = tmpl * torch.where(textured, energy.clamp(min=_MIN_ENERGY).rsqrt(), torch.zeros_like(energy))[:, None, None]

    # Search regions (N, S+2p, S+2p) around the integer centres; cells valid where the patch fits.
    Hc, Wc = cur.shape
    origin = response_origin(ctr, R)  # image position of cell (0, 0)
    span = np.arange(-p, S + p)
    xs, ys = origin[:, 0:1] + span, origin[:, 1:2] + span  # (N, S+2p)
    region = cur[torch.from_numpy(np.clip(ys, 0, Hc - 1))[:, :, None], torch.from_numpy(np.clip(xs, 0, Wc - 1))[:, None, :]]
    cell_x, cell_y = origin[:, 0:1] + np.arange(S), origin[:, 1:2] + np.arange(S)
    ok_x = torch.from_numpy((cell_x - p >= 0) & (cell_x + p <= Wc - 1))
    ok_y = torch.from_numpy((cell_y - p >= 0) & (cell_y + p <= Hc - 1))
    valid = ok_y[:, :, None] & ok_x[:, None, :] & ref_inside[:, None, None]

    # Numerator: each region correlated with its own template (depthwise conv = cross-correlation).
    region = region - region.mean((1, 2), keepdim=True)  # conditioning only: NCC ignores offsets
    num = F.conv2d(region[None], tmpl[:, None], groups=n)[0]  # (N, S, S)
    # Denominator: sum over each patch of (I - mean I)^2 = sum I^2 - (sum I)^2 / K^2, by box sums.
    r64 = region.double()
    box_sum, box_sq = box_sums(r64, K), box_sums(r64 * r64, K)
    var = (box_sq - box_sum * box_sum / (K * K)).clamp(min=0.0).float()
    flat = var <= _MIN_ENERGY
    response = num * torch.where(flat, torch.zeros_like(var), var.clamp(min=_MIN_ENERGY).rsqrt())
    response = torch.where(valid, response.clamp(-1.0, 1.0), torch.zeros_like(response))
    return response, valid
