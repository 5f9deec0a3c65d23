"""Zero-mean normalised cross-correlation (NCC) response maps, batched over keypoints.

Map convention (METHOD_NOTES): the map of keypoint i has (2R+1)^2 cells, one per pixel of the
current image; cell (x, y) is the image position origin_i + (x - R, y - R), origin_i = rint(centre_i)
(see `response_origin`). The value of a cell is the NCC of the reference patch (side 2p+1, sampled
bilinearly at the sub-pixel reference point) with the current-image patch centred on that position:

    NCC = sum (T - mean T)(I - mean I) / sqrt(sum (T - mean T)^2 * sum (I - mean I)^2)   in [-1, 1]

(OpenCV's TM_CCOEFF_NORMED). As the template is made zero-mean and unit-norm, the numerator is a
plain correlation with I, one depthwise convolution for all N maps (each search region with its own
template); the denominator depends on the current image only, so `NccImage` computes it once per
image for every pixel (float64 box sums) and a map gathers its window of it. All windows are cut
from padded copies of the image (`windows.PaddedMap`); no loop over keypoints.
A cell whose patch leaves the current image is invalid (valid = False, value 0); a reference patch
that leaves the reference image makes the whole map invalid; a textureless patch or window gives 0
(a flat map, which the covariance step flags FLAT).

`ncc_response_maps` takes plain images; a tracker that searches the same image many times keeps
`NccImage`s and calls `ncc_maps`.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend import fastcorr
from momentba_plugin.frontend.image import check_points, to_grey_float32
from momentba_plugin.frontend.windows import PaddedMap

#: patch energy (intensity^2 in [0, 1] units, summed over the patch) below which a patch counts as textureless
_MIN_ENERGY = 1e-10


def response_origin(centres, search_radius: int = 20) -> np.ndarray:
    """Image position (x, y) of map cell (0, 0) for search centres (N, 2): rint(centre) - R (int64)."""
    return np.rint(np.asarray(centres, dtype=np.float64)).astype(np.int64) - int(search_radius)


def _radius(name: str, value) -> int:
    r = int(value)
    if r < 1 or r != value:
        raise ConfigError(f"{name}: expected an integer >= 1 (pixels), got {value!r}")
    return r


class NccImage:
    """One image prepared for NCC with (2p+1)^2 patches: `grey` (H, W) float32 in [0, 1] and
    `inv_norm` (H, W) float32 = 1 / sqrt(sum over the patch centred on each pixel of (I - mean I)^2),
    0 where that patch leaves the image or is textureless (computed now with precompute=True, else
    on first use, i.e. when the image is first searched). Keep one per image and pyramid level to
    search it many times."""

    def __init__(self, grey: np.ndarray, patch_radius: int = 4, precompute: bool = False):
        self.grey = np.ascontiguousarray(grey, dtype=np.float32)
        if self.grey.ndim != 2:
            raise ConfigError(f"NccImage: expected a 2-D grey image, got shape {self.grey.shape}")
        self.patch_radius = _radius("patch_radius", patch_radius)
        self.shape = self.grey.shape
        self.padded_grey = PaddedMap(self.grey, "edge")
        self._inv_norm: PaddedMap | None = None
        if precompute:
            self._inv_norm = PaddedMap(_inverse_patch_norm(self.grey, self.patch_radius), "zero")

    @property
    def inv_norm(self) -> PaddedMap:
        """`inv_norm` as a PaddedMap (zero border) to cut windows from."""
        if self._inv_norm is None:
            self._inv_norm = PaddedMap(_inverse_patch_norm(self.grey, self.patch_radius), "zero")
        return self._inv_norm

    def patches(self, points: np.ndarray, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Bilinear (N, 2r+1, 2r+1) patches around sub-pixel points (N, 2) (x, y) and inside (N,)
        (every sample within [0, W-1] x [0, H-1]); samples outside take the nearest edge pixel."""
        H, W = self.shape
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        inside = ((points[:, 0] - radius >= 0) & (points[:, 0] + radius <= W - 1)
                  & (points[:, 1] - radius >= 0) & (points[:, 1] + radius <= H - 1))
        corner = np.floor(points)
        frac = (points - corner).astype(np.float32)
        block = self.padded_grey.windows(corner.astype(np.int64) - radius, 2 * radius + 2)  # (N, K+1, K+1)
        fx, fy = frac[:, 0, None, None], frac[:, 1, None, None]
        rows = block[:, :, :-1] * (1 - fx) + block[:, :, 1:] * fx
        return torch.from_numpy(rows[:, :-1] * (1 - fy) + rows[:, 1:] * fy), torch.from_numpy(inside)


def _inverse_patch_norm(grey: np.ndarray, p: int) -> np.ndarray:
    """(H, W) float32: 1 / sqrt(sum (I - mean I)^2) over the (2p+1)^2 patch centred on each pixel,
    from float64 box sums of I and I^2 (so the difference does not cancel); 0 where the patch leaves
    the image or is textureless (energy <= _MIN_ENERGY). OpenCV does the passes (half the time of
    the same arithmetic in numpy)."""
    K = 2 * p + 1
    box = cv2.boxFilter(grey, cv2.CV_64F, (K, K), normalize=False, borderType=cv2.BORDER_CONSTANT)
    box_sq = cv2.sqrBoxFilter(grey, cv2.CV_64F, (K, K), normalize=False, borderType=cv2.BORDER_CONSTANT)
    energy = cv2.scaleAdd(np.multiply(box, box, out=box), -1.0 / (K * K), box_sq).astype(np.float32)
    blank = energy <= _MIN_ENERGY
    out = cv2.pow(np.maximum(energy, _MIN_ENERGY, out=energy), -0.5)
    out[blank] = 0.0
    out[:p], out[-p:], out[:, :p], out[:, -p:] = 0.0, 0.0, 0.0, 0.0
    return out


def sample_patches(image: torch.Tensor, points: np.ndarray, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear (N, 2r+1, 2r+1) float32 patches of image (H, W) around sub-pixel points (N, 2); and
    inside (N,) (every sample lies within [0, W-1] x [0, H-1]; outside it the edge pixels repeat)."""
    return NccImage(image.detach().cpu().numpy(), radius).patches(points, radius)


def ncc_maps(ref: NccImage, cur: NccImage, ref_points, centres, search_radius: int = 20):
    """`ncc_response_maps` on prepared images (same patch radius); see there."""
    if ref.patch_radius != cur.patch_radius:
        raise ConfigError(f"ncc_maps: patch radii differ (ref {ref.patch_radius}, cur {cur.patch_radius})")
    p, R = ref.patch_radius, _radius("search_radius", search_radius)
    pts = check_points("ref_points", ref_points)
    n = pts.shape[0]
    ctr = check_points("centres", centres, n)
    S = 2 * R + 1
    if n == 0:
        return torch.zeros(0, S, S), torch.zeros(0, S, S, dtype=torch.bool)
    if fastcorr.available(R, p):  # the same maps from the compiled kernel (frontend/_fastcorr.c)
        resp, valid = fastcorr.ncc_maps(ref.grey, cur.grey, cur.inv_norm.array, pts, response_origin(ctr, R), p, R)
        return torch.from_numpy(resp), torch.from_numpy(valid)

    # Templates: zero-mean, unit norm; all zero when textureless or when the reference patch leaves
    # the reference image, which makes the whole map 0.
    tmpl, ref_inside = ref.patches(pts, p)
    tmpl = tmpl - tmpl.mean((1, 2), keepdim=True)
    energy = (tmpl * tmpl).sum((1, 2))
    usable = (energy > _MIN_ENERGY) & ref_inside
    tmpl = tmpl * torch.where(usable, energy.clamp(min=_MIN_ENERGY).rsqrt(), torch.zeros_like(energy))[:, None, None]

    # Cells valid where the current patch fits in the image (and the reference patch in its image).
    Hc, Wc = cur.shape
    origin = response_origin(ctr, R)  # image position of cell (0, 0)
    cell_x, cell_y = origin[:, 0:1] + np.arange(S), origin[:, 1:2] + np.arange(S)
    ok_x = (cell_x - p >= 0) & (cell_x + p <= Wc - 1)
    ok_y = (cell_y - p >= 0) & (cell_y + p <= Hc - 1) & ref_inside.numpy()[:, None]
    valid = torch.from_numpy(ok_y[:, :, None] & ok_x[:, None, :])

    # Numerator: each search region (S+2p)^2 correlated with its own template (depthwise conv =
    # cross-correlation). The region's centre pixel is subtracted for conditioning only: the template
    # is zero-mean, so an offset does not change the result, but without it float32 sums of 81 values
    # near the image level lose the digits that the division by a low-contrast window's norm
    # magnifies (errors 1e-2 instead of 1e-4, see the tests). Any value near the local level works;
    # the centre pixel is one read (the region's mean was a 4x slower pass).
    region = cur.padded_grey.windows(origin - p, S + 2 * p)
    mid = R + p
    np.subtract(region, region[:, mid, mid, None, None].copy(), out=region)
    num = F.conv2d(torch.from_numpy(region)[None], tmpl[:, None], groups=n)[0]  # (N, S, S)
    # Denominator: the current image's per-pixel 1 / patch norm (0 where invalid or textureless).
    num *= torch.from_numpy(cur.inv_norm.windows(origin, S))
    return num.clamp_(-1.0, 1.0), valid


def ncc_response_maps(ref_image, cur_image, ref_points, centres, patch_radius: int = 4, search_radius: int = 20):
    """NCC response maps of N reference points over search windows of the current image.

    ref_image, cur_image: (H, W) or (H, W, C) numpy images (any dtype `to_grey_float32` accepts; the
    two may differ in size). ref_points: (N, 2) sub-pixel (x, y) px in the reference image. centres:
    (N, 2) search centres (predictions) in the current image, rounded with rint. patch_radius p: the
    patch is (2p+1)^2 (4 -> 9x9). search_radius R: the map is (2R+1)^2 (20 -> 41x41).

    Returns (response (N, 2R+1, 2R+1) float32 torch in [-1, 1], valid (N, 2R+1, 2R+1) bool torch).
    """
    p = _radius("patch_radius", patch_radius)
    _radius("search_radius", search_radius)
    ref = NccImage(to_grey_float32(ref_image, "ref_image"), p)
    cur = NccImage(to_grey_float32(cur_image, "cur_image"), p)
    return ncc_maps(ref, cur, ref_points, centres, search_radius)
