"""Integer argmax and sub-pixel refinement of N response maps.

Sub-pixel fit: least squares of f(u, v) = a + b u + c v + d u^2 + e u v + g v^2 to the 3x3 cells
around the argmax (u, v in {-1, 0, 1}, u = column offset). On that grid the normal equations
decouple into

    b = sum(u f) / 6,   c = sum(v f) / 6,   e = sum(u v f) / 4,
    d = sum(u^2 f) / 2 - sum(f) / 3,   g = sum(v^2 f) / 2 - sum(f) / 3,

(one (9, 5) matrix product for all maps), so the fit is exact for a sampled quadratic. The peak
offset is the Newton step -H^-1 (b, c) with H = [[2d, e], [e, 2g]] when H is negative definite;
otherwise (a ridge or a saddle) each axis with negative curvature gets its 1-D step -b/(2d)
(resp. -c/(2g)) and the other none. The offset is clamped to +-0.5 cell per axis. An argmax on the
map edge or beside a masked cell has no 3x3 neighbourhood: it stays at the integer cell and is
flagged BORDER_PEAK.

Where `fastpath.eligible` (CPU float32 maps, no autograd), `subpixel_peak` runs the compiled
kernel (`_fastpeaks.c`: the same argmax and fit in one pass per map); this code is its reference.
"""
from __future__ import annotations

import numpy as np
import torch

from momentba_plugin.covariance import fastpath
from momentba_plugin.covariance.flags import CovFlag


def _fit_matrix() -> torch.Tensor:
    """(9, 5) matrix taking the row-major 3x3 values f[v, u] to the fit coefficients (b, c, e, d, g)."""
    v, u = np.mgrid[-1:2, -1:2].reshape(2, 9).astype(np.float64)
    return torch.from_numpy(np.stack([u / 6, v / 6, u * v / 4, u * u / 2 - 1 / 3, v * v / 2 - 1 / 3], 1))


_FIT = _fit_matrix()


def flat_argmax(C: torch.Tensor) -> torch.Tensor:
    """(N,) int64 flat index (row-major) of the maximum of each map C (N, H, W); the first NaN wins.

    On CPU this is numpy's argmax (a single SIMD pass, about 3x faster than torch's on this kind of
    array); elsewhere torch's.
    """
    C = C.detach()
    N = C.shape[0]
    if C.device.type == "cpu" and C.dtype in (torch.float32, torch.float64) and N and C[0].numel():
        return torch.from_numpy(np.argmax(C.flatten(1).numpy(), axis=1))
    return C.flatten(1).argmax(1)


def argmax_2d(C: torch.Tensor, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat index (N,) int64 of the maximum over the valid cells of maps C (N, H, W), and that
    maximum (N,) (detached; NaN / +inf where a valid cell holds one, -inf where no cell is valid).

    Cells outside `valid` may hold anything (NaN included). The argmax is taken over the whole map
    first; only maps whose winner lies outside `valid` (rare: an NCC map holds 0 there) are
    searched again with those cells at -inf. That is exact: a maximum of the whole map that is a
    valid cell is also the first maximum of the valid cells.
    """
    N = C.shape[0]
    C = C.detach()
    idx = flat_argmax(C)
    peak = C.flatten(1).gather(1, idx[:, None])[:, 0]
    if valid is not None and N:
        redo = ~valid.flatten(1).gather(1, idx[:, None])[:, 0]
        if bool(redo.any()):
            rows = redo.nonzero()[:, 0]
            masked = torch.where(valid[rows], C[rows], float("-inf")).reshape(len(rows), -1)
            idx[rows] = flat_argmax(masked[:, None])
            peak[rows] = masked.gather(1, idx[rows, None])[:, 0]
    return idx, peak


def subpixel_offset(C: torch.Tensor, idx: torch.Tensor,
                    valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Quadratic-fit offset (N, 2) (x, y) in cells, in [-0.5, 0.5], and the BORDER_PEAK bool (N,),
    around the flat argmax indices idx (N,) of maps C (N, H, W).

    Cells outside `valid` or non-finite in the 3x3 neighbourhood make the map a border peak with
    offset 0. Differentiable in C.
    """
    N, H, W = C.shape
    ij = torch.stack([idx % W, idx // W], 1)  # (N, 2) integer (x, y)
    last = torch.tensor([W - 1, H - 1], device=C.device)
    border = ~((ij > 0) & (ij < last)).all(1)  # also every map narrower than 3 cells
    centre = torch.minimum(ij.clamp(min=1), (last - 1).clamp(min=1))
    flat_idx = ((centre[:, 1] * W + centre[:, 0])[:, None] + _neighbour_offsets(W, C.device)).clamp(0, H * W - 1)
    f = torch.gather(C.flatten(1), 1, flat_idx)  # (N, 9) row-major 3x3
    if valid is not None:
        border |= ~torch.gather(valid.flatten(1), 1, flat_idx).all(1)
    border |= ~torch.isfinite(f).all(1)  # a NaN / inf among the nine (each: a float32 sum may overflow)
    # the fit in float64 (as the compiled kernel does it): float32 products of values near 3e38 overflow
    f = f.masked_fill(border[:, None], 0.0).to(torch.float64)

    coef = f @ _FIT.to(f)
    slope, e, curv = coef[:, 0:2], coef[:, 2:3], coef[:, 3:5]  # (b, c), e, (d, g)
    det = 4.0 * curv.prod(1, keepdim=True) - e * e
    peak2d = (curv[:, 0:1] < 0) & (det > 0)
    newton = (e * slope.flip(1) - 2.0 * curv.flip(1) * slope) / det.masked_fill(~peak2d, 1.0)  # -H^-1 (b, c)
    convex = curv >= 0
    axis_step = (slope / (-2.0 * curv.masked_fill(convex, -1.0))).masked_fill(convex, 0.0)  # -b / 2d, -c / 2g
    off = torch.where(peak2d, newton, axis_step).clamp(-0.5, 0.5)  # border maps have f = 0, hence offset 0
    return off.to(C.dtype), border


def _neighbour_offsets(W: int, device) -> torch.Tensor:
    """(9,) flat offsets of the row-major 3x3 neighbourhood in a map of width W."""
    u = torch.arange(-1, 2, device=device)
    return (u[:, None] * W + u[None, :]).flatten()


def subpixel_peak(C: torch.Tensor, valid: torch.Tensor | None = None):
    """Sub-pixel maximum of maps C (N, H, W) over the cells of `valid` (others may hold anything).

    Returns (mu (N, 2) in map cells, x = column, y = row; peak value (N,), -inf where no cell is
    valid; flags (N,) int32 with BORDER_PEAK). mu is differentiable in C through the fit.
    """
    if fastpath.eligible(C, valid):
        out = fastpath.covariance(C, valid, fastpath.LOCATE)
        return out["mu"], out["peak"], out["peak_flags"]
    idx, peak = argmax_2d(C, valid)
    off, border = subpixel_offset(C, idx, valid)
    W = C.shape[2]
    mu = torch.stack([idx % W, idx // W], -1).to(C.dtype) + off
    return mu, peak, border.to(torch.int32) * int(CovFlag.BORDER_PEAK)
