"""Förstner structure-tensor covariance: the classical baseline behind DAC.

    M(p) = sum_{q in window(p)} grad I(q) grad I(q)^T,     Sigma(p) = scale * M(p)^-1   (px^2)

with central-difference gradients, a (2w+1)^2 box window around the rounded point, and the
eigenvalues of Sigma clamped to [eig_min, eig_max] (a textureless window gives eig_max * I).
`scale` is the variance of the intensity (or score) noise, in intensity^2: Sigma is linear in it,
so it is calibrated like tau. The "image" is either one image shared by all points or one score
map per point (e.g. the response maps themselves).
"""
from __future__ import annotations

import numpy as np
import torch

from momentba_plugin.covariance import checks
from momentba_plugin.covariance.spectral import clamped_inverse
from momentba_plugin.errors import ConfigError


def gradient_products(I: torch.Tensor, valid: torch.Tensor | None = None):
    """(Ixx, Ixy, Iyy, ok) of images I (B, H, W): central differences, ok False where a
    neighbour is missing (image border or a masked cell)."""
    B, H, W = I.shape
    Ix = torch.zeros_like(I)
    Iy = torch.zeros_like(I)
    Ix[:, :, 1:-1] = 0.5 * (I[:, :, 2:] - I[:, :, :-2])
    Iy[:, 1:-1, :] = 0.5 * (I[:, 2:, :] - I[:, :-2, :])
    ok = torch.zeros(B, H, W, dtype=torch.bool, device=I.device)
    ok[:, 1:-1, 1:-1] = True
    if valid is not None:
        v = valid
        ok[:, 1:-1, 1:-1] &= v[:, 1:-1, 2:] & v[:, 1:-1, :-2] & v[:, 2:, 1:-1] & v[:, :-2, 1:-1]
    Ix = torch.where(ok, Ix, torch.zeros_like(Ix))
    Iy = torch.where(ok, Iy, torch.zeros_like(Iy))
    return Ix * Ix, Ix * Iy, Iy * Iy, ok


def structure_tensor(image: torch.Tensor, points: torch.Tensor, window: int = 2,
                     valid: torch.Tensor | None = None) -> torch.Tensor:
    """Box-window structure tensors M (N, 2, 2) at points (N, 2) (x, y px) of image (H, W) or (N, H, W)."""
    per_point = image.ndim == 3
    I = image if per_point else image[None]
    Ixx, Ixy, Iyy, ok = gradient_products(I, None if valid is None else (valid if per_point else valid[None]))
    B, H, W = I.shape
    k = torch.arange(-window, window + 1, device=I.device)
    centre = torch.round(points).long()
    xs = centre[:, 0:1, None] + k[None, None, :]  # (N, 1, K)
    ys = centre[:, 1:2, None] + k[None, :, None]  # (N, K, 1)
    inside = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    xs, ys = xs.clamp(0, W - 1), ys.clamp(0, H - 1)
    b = (torch.arange(points.shape[0], device=I.device) if per_point else torch.zeros(points.shape[0], dtype=torch.long, device=I.device))[:, None, None]
    use = (inside & ok[b, ys, xs]).to(I.dtype)
    sxx = (Ixx[b, ys, xs] * use).sum((1, 2))
    sxy = (Ixy[b, ys, xs] * use).sum((1, 2))
    syy = (Iyy[b, ys, xs] * use).sum((1, 2))
    return torch.stack([torch.stack([sxx, sxy], -1), torch.stack([sxy, syy], -1)], -2)


def structure_covariance(image, points, *, window: int = 2, scale: float = 1.0, eig_min: float, eig_max: float,
                         valid=None) -> torch.Tensor:
    """Structure-tensor covariance Sigma = scale * M^-1 (N, 2, 2), px^2, eigenvalues in [eig_min, eig_max].

    image: (H, W) grey image shared by all points, or (N, H, W) one score map per point (numpy or
    torch; a float tensor keeps its dtype, anything else becomes float32). points: (N, 2) pixel
    (x = column, y = row) of that image / map. window: box radius in pixels (window 2 = 5x5).
    scale: intensity (score) noise variance. valid: optional bool mask of the image's shape.
    Differentiable in image.
    """
    if isinstance(image, np.ndarray):
        image = torch.from_numpy(np.ascontiguousarray(image))
    if not isinstance(image, torch.Tensor) or image.ndim not in (2, 3):
        raise ConfigError(f"image: expected a (H, W) image or (N, H, W) score maps, got {tuple(getattr(image, 'shape', ()))}")
    if not image.is_floating_point():
        image = image.float()
    if int(window) != window or window < 1:
        raise ConfigError(f"window: expected an integer radius >= 1 (pixels), got {window!r}")
    lo, hi = checks.eig_bounds(eig_min, eig_max)
    scale = checks.positive("scale", scale)
    pts = checks.points("points", points, points.shape[0] if hasattr(points, "shape") else len(points), image)
    if image.ndim == 3 and image.shape[0] != pts.shape[0]:
        raise ConfigError(f"image: {image.shape[0]} score maps for {pts.shape[0]} points; expected one per point")
    if valid is not None:
        valid = torch.as_tensor(valid, dtype=torch.bool, device=image.device)
        if valid.shape != image.shape:
            raise ConfigError(f"valid: expected shape {tuple(image.shape)}, got {tuple(valid.shape)}")
    M = structure_tensor(image, pts, int(window), valid)
    Sigma, _ = clamped_inverse(M, scale, lo, hi)
    return Sigma
