"""The learned tracker's network: a small CNN giving a keypoint score map and dense, L2-normalised
descriptors, both at 1/2 resolution (cell (j, i) of a map is image pixel (2i, 2j)).

Budget (METHOD_NOTES): one thin 3x3 layer at full resolution, the rest at 1/2 and 1/4, about
0.5 GMAC for 640x480. The 1/4-resolution context is upsampled and fused with the 1/2-resolution
features; correlation windows are then interpolated bilinearly (see `correlation.py`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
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

    @torch.inference_mode()
    def infer(self, image: np.ndarray, bf16: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """`forward` of one (H, W) float32 image for CPU inference: (score logits (h, w), unit-length
        descriptors (h*w, D), cell (j, i) in row j*w + i), the same values as forward + normalisation
        up to float rounding (see the tests) and about 15% cheaper, as it runs channels-last (call
        `.to(memory_format=torch.channels_last)` on the module first, else it is slower), does the
        one-channel first layer as OpenCV 3x3 filters (torch's convolution is slow with one input
        channel), the 1x1 fuse layer as two matrix products on the half-resolution and upsampled
        features (no concatenation) and both heads as one product, giving the descriptor rows directly.

        bf16: run the 3x3 convolutions at 1/2 and 1/4 resolution in bfloat16 (CPU autocast; oneDNN
        accumulates in float32), the fuse layer and the heads in float32. About 2x faster for those
        layers where the CPU has AMX (`bf16_is_fast`); features differ from float32 by about 0.2%
        (relative norm), unit descriptors by a cosine above 0.9999; tracking accuracy in docs/frontend-and-training.md."""
        x = _normalise(torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))[None, None])[0, 0].numpy()
        conv = self.full[0]
        first = np.empty((conv.out_channels,) + x.shape, np.float32)
        for k in range(conv.out_channels):  # zero padding and cross-correlation, as Conv2d(padding=1)
            cv2.filter2D(x, -1, conv.weight[k, 0].numpy(), dst=first[k], borderType=cv2.BORDER_CONSTANT,
                         delta=float(conv.bias[k]))
        hwc = torch.from_numpy(cv2.merge(list(first))).relu_().reshape(*x.shape, -1)  # (H, W, c1)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            half = self.down2(hwc.permute(2, 0, 1)[None])  # an NCHW view of channels-last memory
            quarter = self.down4(half)
        half, quarter = half.float(), quarter.float()  # no copy in float32
        up = F.interpolate(quarter, size=half.shape[-2:], mode="bilinear", align_corners=False)
        h, w = half.shape[-2:]
        rows = lambda t: t[0].permute(1, 2, 0).reshape(h * w, -1)  # channels-last -> (h*w, C) view
        fuse, c2 = self.fuse[0], half.shape[1]
        weight = fuse.weight[:, :, 0, 0]
        feat = torch.addmm(fuse.bias, rows(half), weight[:, :c2].T).addmm_(rows(up), weight[:, c2:].T).relu_()
        heads_w = torch.cat([self.score_head.weight, self.desc_head.weight])[:, :, 0, 0]
        heads_b = torch.cat([self.score_head.bias, self.desc_head.bias])
        out = torch.addmm(heads_b, feat, heads_w.T)  # (h*w, 1 + D)
        desc = out[:, 1:]
        desc = desc / torch.linalg.vector_norm(desc, dim=1, keepdim=True).clamp_min(1e-12)
        return out[:, 0].reshape(h, w).numpy(), desc.numpy()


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
