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


@dataclass(frozen=True)
class NetworkConfig:
    """Channel widths: c1 (full res), c2 (1/2), c4 (1/4); desc_dim: descriptor length."""

    c1: int = 8
    c2: int = 16
    c4: int = 32
    desc_dim: int = 16

    def to_dict(self) -> dict:
        return asdict(self)


def _conv(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.ReLU(inplace=True))


class DescriptorNet(nn.Module):
    """forward(images (B,1,H,W) float32 in [0,1]) -> (score_logits (B,1,h,w), desc (B,D,h,w)),
    h = floor((H-1)/2)+1, w likewise. The descriptors are NOT yet unit length: normalise along D
    (`F.normalize(desc, dim=1)` in training; `channels_last_unit` at inference, which is faster)."""

    def __init__(self, config: NetworkConfig = NetworkConfig()):
        super().__init__()
        self.config = config
        c1, c2, c4, d = config.c1, config.c2, config.c4, config.desc_dim
        self.full = _conv(1, c1)
        self.down2 = nn.Sequential(_conv(c1, c2, 2), _conv(c2, c2))
        self.down4 = nn.Sequential(_conv(c2, c4, 2), _conv(c4, c4), _conv(c4, c4))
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
