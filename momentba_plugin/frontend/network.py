"""The learned tracker's network: a small CNN giving a keypoint score map and dense, L2-normalised
descriptors, both at 1/2 resolution (cell (j, i) of a map is image pixel (2i, 2j)).

Budget (METHOD_NOTES): one thin 3x3 layer at full resolution, the rest at 1/2 and 1/4, about
0.5 GMAC for 640x480. The 1/4-resolution context is upsampled and fused with the 1/2-resolution
features; correlation windows are then interpolated bilinearly (see `correlation.py`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

#: the network's output maps are at this stride (image px per map cell).
STRIDE = 2
#: `DescriptorNet.infer` runs the fuse layer and the heads on strips of this many half-resolution rows
#: (640 px wide: 320 cells x 32 rows x 32 channels = 1.3 MB of features per strip, in cache)
INFER_STRIP_ROWS = 32


@dataclass(frozen=True)
class NetworkConfig:
    """Channel widths: c1 (full res), c2 (1/2), c4 (1/4); desc_dim: descriptor length; separable:
    the 3x3 layers that keep their width (one at 1/2, two at 1/4 resolution) as depthwise 3x3 +
    pointwise 1x1 (a quarter less network time at 640x480; docs/frontend-and-training.md)."""

    c1: int = 8
    c2: int = 16
    c4: int = 32
    desc_dim: int = 16
    separable: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


def _conv(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.ReLU(inplace=True))


def _separable_conv(channels):
    """A 3x3 layer of `channels` -> `channels` as a depthwise 3x3 and a pointwise 1x1, then ReLU."""
    return nn.Sequential(nn.Conv2d(channels, channels, 3, 1, 1, groups=channels),
                         nn.Conv2d(channels, channels, 1), nn.ReLU(inplace=True))


class DescriptorNet(nn.Module):
    """forward(images (B,1,H,W) float32 in [0,1]) -> (score_logits (B,1,h,w), desc (B,D,h,w)),
    h = floor((H-1)/2)+1, w likewise. The descriptors are NOT yet unit length: normalise along D
    (`F.normalize(desc, dim=1)` in training; `channels_last_unit` at inference, which is faster)."""

    def __init__(self, config: NetworkConfig = NetworkConfig()):
        super().__init__()
        self.config = config
        c1, c2, c4, d = config.c1, config.c2, config.c4, config.desc_dim
        self.full = _conv(1, c1)
        same = _separable_conv if config.separable else (lambda c: _conv(c, c))
        self.down2 = nn.Sequential(_conv(c1, c2, 2), same(c2))
        self.down4 = nn.Sequential(_conv(c2, c4, 2), same(c4), same(c4))
        self.fuse = nn.Sequential(nn.Conv2d(c2 + c4, c4, 1), nn.ReLU(inplace=True))
        self.desc_head = nn.Conv2d(c4, d, 1)
        self.score_head = nn.Conv2d(c4, 1, 1)

    def forward(self, images: torch.Tensor):
        x = _normalise(images)
        half = self.down2(self.full(x))
        quarter = self.down4(half)
        up = F.interpolate(quarter, size=half.shape[-2:], mode="bilinear", align_corners=False)
        feat = self.fuse(torch.cat([half, up], dim=1))
        return self.score_head(feat), self.desc_head(feat)

    @torch.inference_mode()
    def infer(self, image: np.ndarray, bf16: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """`forward` of one (H, W) float32 image for CPU inference: (score logits (h, w), unit-length
        descriptors (h*w, D), cell (j, i) in row j*w + i), the same values as forward + normalisation
        up to float rounding (see the tests) and cheaper, as it runs channels-last (call
        `.to(memory_format=torch.channels_last)` on the module first, else it is slower; the
        one-channel first layer then writes its output channels-last too), and does the 1x1 fuse
        layer as two matrix products without the concatenation: its
        quarter-resolution part before the bilinear upsampling (both are linear, so they commute),
        its half-resolution part, the ReLU, the heads and the descriptors' normalisation on strips of
        `INFER_STRIP_ROWS` rows whose features stay in cache (timings in
        docs/frontend-and-training.md, "Speed").

        bf16: run the 3x3 convolutions at 1/2 and 1/4 resolution in bfloat16 (CPU autocast; oneDNN
        accumulates in float32), the fuse layer and the heads in float32. About 2x faster for those
        layers where the CPU has AMX (`bf16_is_fast`); features differ from float32 by about 0.2%
        (relative norm), unit descriptors by a cosine above 0.9999; tracking accuracy in docs/frontend-and-training.md."""
        x = _normalise(torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))[None, None])
        first = self._first_layer(x)  # channels-last (the module's weights are): (H, W, c1) in memory
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            half = self.down2(first)
            quarter = self.down4(half)
        half, quarter = half.float(), quarter.float()  # no copy in float32
        h, w = half.shape[-2:]
        rows = lambda t: t[0].permute(1, 2, 0).reshape(-1, t.shape[1])  # channels-last -> (cells, C) view
        fuse, c2 = self.fuse[0], half.shape[1]
        fuse_half, fuse_quarter = fuse.weight[:, :c2, 0, 0].T, fuse.weight[:, c2:, 0, 0].T
        # the fuse layer's quarter-resolution half (and its bias) applied before the upsampling, which
        # is linear per channel, so at a quarter of the cells: (hq*wq, c4), seen as (1, c4, hq, wq)
        q = torch.addmm(fuse.bias, rows(quarter), fuse_quarter)
        q = q.reshape(1, *quarter.shape[-2:], -1).permute(0, 3, 1, 2)
        feat = rows(F.interpolate(q, size=(h, w), mode="bilinear", align_corners=False))  # (h*w, c4)
        half_rows = rows(half)
        score, desc = torch.empty(h * w, 1), torch.empty(h * w, self.desc_head.out_channels)
        score_w, desc_w = self.score_head.weight[:, :, 0, 0].T, self.desc_head.weight[:, :, 0, 0].T
        step = INFER_STRIP_ROWS * w
        for a in range(0, h * w, step):  # strips of rows, so that each one's features stay in cache
            f = feat[a:a + step].addmm_(half_rows[a:a + step], fuse_half).relu_()
            torch.addmm(self.score_head.bias, f, score_w, out=score[a:a + step])
            d = torch.addmm(self.desc_head.bias, f, desc_w, out=desc[a:a + step])
            d /= torch.linalg.vector_norm(d, dim=1, keepdim=True).clamp_min_(1e-12)
        return score.reshape(h, w).numpy(), desc.numpy()

    def _first_layer(self, x: torch.Tensor) -> torch.Tensor:
        """`self.full(x)` for one (1, 1, H, W) image, always through oneDNN where torch has it. torch
        sends a one-image, one-channel 3x3 convolution of fewer than 20480 pixels (the 160x120 level of
        a 640x480 pyramid) to its slow im2col path: 1.41 against 0.14 ms there, the same output within
        float rounding (5e-7); larger images already take oneDNN."""
        conv = self.full[0]
        if not torch.backends.mkldnn.is_available():
            return self.full(x)
        out = torch.ops.aten.mkldnn_convolution(x, conv.weight, conv.bias, conv.padding, conv.stride,
                                                conv.dilation, conv.groups)
        return out.relu_()


def bf16_is_fast() -> bool:
    """True where bfloat16 convolutions beat float32 on this CPU: oneDNN with AMX tiles (measured on
    a Xeon with AMX-BF16: the 1/2- and 1/4-resolution layers 12.6 -> 6.4 ms at 640x480, one thread).
    Without AMX oneDNN has no bf16 matrix unit to use, so float32 stays (not measured on such a CPU)."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError):  # a torch without the (private) probe: stay in float32
        return False


def _normalise(images: torch.Tensor) -> torch.Tensor:
    """Per-image zero mean, unit standard deviation (photometric invariance to gain and offset)."""
    mean = images.mean(dim=(-2, -1), keepdim=True)
    std = images.std(dim=(-2, -1), keepdim=True).clamp_min(1e-3)
    return (images - mean) / std


def channels_last_unit(desc: torch.Tensor) -> np.ndarray:
    """(1, D, h, w) raw descriptors -> (h*w, D) float32 numpy rows of unit length (the gather layout)."""
    flat = desc[0].permute(1, 2, 0).reshape(-1, desc.shape[1]).numpy()
    norm = np.sqrt(np.einsum("ij,ij->i", flat, flat))
    return flat / np.maximum(norm, 1e-12)[:, None]
