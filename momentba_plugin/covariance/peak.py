"""Integer argmax and sub-pixel refinement of N response maps.

Sub-pixel fit: least squares of f(u, v) = a + b u + c v + d u^2 + e u v + g v^2 to the 3x3 cells
around the argmax (u, v in {-1, 0, 1}, u = column offset). On that grid the normal equations
decouple into

    b = sum(u f) / 6,   c = sum(v f) / 6,   e = sum(u v f) / 4,
    d = sum(u^2 f) / 2 - sum(f) / 3,   g = sum(v^2 f) / 2 - sum(f) / 3,

so the fit is exact for a sampled quadratic. The peak offset is the Newton step -H^-1 (b, c) with
H = [[2d, e], [e, 2g]] when H is negative definite; otherwise (a ridge or a saddle) each axis with
negative curvature gets its 1-D step -b/(2d) (resp. -c/(2g)) and the other none. The offset is
clamped to +-0.5 cell per axis. An argmax on the map edge or beside a masked cell has no 3x3
neighbourhood: it stays at the integer cell and is flagged BORDER_PEAK.
"""
from __future__ import annotations

import torch

from momentba_plugin.covariance.flags import CovFlag

_U = torch.tensor([-1.0, 0.0, 1.0])


def argmax_2d(C: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Max value (N,) and its (ix, iy) integer cell, long (N,), of maps C (N, H, W). NaN wins (propagates).

    Row maxima first (a vectorised `amax`), then the argmax within the winning row: cheaper on CPU
    than an argmax over the flattened map.
    """
    C = C.detach()
    peak, iy = C.amax(2).max(1)
    ix = C[torch.arange(C.shape[0], device=C.device), iy].argmax(1)
    return peak, ix, iy


def subpixel_offset(C: torch.Tensor, ix: torch.Tensor, iy: torch.Tensor,
                    valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Quadratic-fit offset (N, 2) (x, y) in cells, in [-0.5, 0.5], and the BORDER_PEAK bool (N,).

    C: (N, H, W) finite at the 3x3 neighbourhoods used (masked cells may be -inf: those maps are
    flagged, their offset is 0). Differentiable in C.
    """
    N, H, W = C.shape
    border = (ix == 0) | (ix == W - 1) | (iy == 0) | (iy == H - 1)
    cx = ix.clamp(1, max(W - 2, 1))
    cy = iy.clamp(1, max(H - 2, 1))
    u = torch.arange(-1, 2, device=C.device)
    offsets = (u[:, None] * W + u[None, :]).flatten()  # 3x3 neighbourhood in flat cells, row-major
    flat_idx = ((cy * W + cx)[:, None] + offsets).clamp(0, H * W - 1)  # (N, 9)
    f = torch.gather(C.flatten(1), 1, flat_idx).view(N, 3, 3)  # f[v, u]
    if valid is not None:
        border = border | ~torch.gather(valid.flatten(1), 1, flat_idx).all(1)
    if W < 3 or H < 3:
        border = torch.ones_like(border)
    f = torch.where(border[:, None, None] | ~torch.isfinite(f), torch.zeros_like(f), f)

    uu = _U.to(C)
    s0 = f.sum((1, 2))
    b = (f * uu[None, None, :]).sum((1, 2)) / 6.0
    c = (f * uu[None, :, None]).sum((1, 2)) / 6.0
    e = (f * uu[None, :, None] * uu[None, None, :]).sum((1, 2)) / 4.0
    d = (f * (uu * uu)[None, None, :]).sum((1, 2)) / 2.0 - s0 / 3.0
    g = (f * (uu * uu)[None, :, None]).sum((1, 2)) / 2.0 - s0 / 3.0

    det = 4.0 * d * g - e * e
    peak2d = (d < 0) & (det > 0)
    det_s = torch.where(peak2d, det, torch.ones_like(det))
    ox2 = -(2.0 * g * b - e * c) / det_s
    oy2 = -(2.0 * d * c - e * b) / det_s
    ox1 = torch.where(d < 0, -b / (2.0 * torch.where(d < 0, d, -torch.ones_like(d))), torch.zeros_like(d))
    oy1 = torch.where(g < 0, -c / (2.0 * torch.where(g < 0, g, -torch.ones_like(g))), torch.zeros_like(g))
    off = torch.stack([torch.where(peak2d, ox2, ox1), torch.where(peak2d, oy2, oy1)], -1).clamp(-0.5, 0.5)
    off = torch.where(border[:, None], torch.zeros_like(off), off)
    return off, border


def subpixel_peak(C: torch.Tensor, valid: torch.Tensor | None = None):
    """Sub-pixel maximum of maps C (N, H, W) (masked cells already -inf).

    Returns (mu (N, 2) in map cells, x = column, y = row; peak value (N,); flags (N,) int32 with
    BORDER_PEAK). mu is differentiable in C through the fit.
    """
    peak, ix, iy = argmax_2d(C)
    off, border = subpixel_offset(C, ix, iy, valid)
    mu = torch.stack([ix, iy], -1).to(C.dtype) + off
    return mu, peak, border.int().to(torch.int32) * int(CovFlag.BORDER_PEAK)
