"""The covariance of a wrong coarse choice: the second moment of a coarse level's response mass
away from the cell the level chose.

The final map's moment covariance describes the match about its own peak, within the final search
window. A track whose coarse level chose the wrong one of several similar places (repeated keys,
a grid of windows, two like corners) ends with a sharp final peak at the wrong place and a small
covariance: the final map cannot see the alternative, which lies outside it. The coarse map can.
Under softmax(C / tau) over its valid cells, the probability mass P_k of the cells farther than
`exclude` cells from the chosen cell c is the chance that the search went to the wrong mode, and

    Sigma_amb = s^2 * sum_{k : |k - c| > exclude} P_k (k - c)(k - c)^T        (px^2, s = px per cell)

is the second moment of the displacement that such an error would cause (no window: a far
alternative matters most). `SimilarityTracker` adds `coarse_ambiguity` times the sum of it over the
coarse levels that moved the search centre to the final covariance (a level that keeps its centre,
the prediction or the keypoint, chose nothing among the map's modes); TrackerOptions.coarse_ambiguity,
docs/covariance.md "A wrong coarse choice".
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch


#: C / tau below the map's maximum, beyond which a cell's probability counts as exp(-40) = 4e-18 (no
#: float32 denormals, which are about 10x slower to compute with; the far cells' second moment moves
#: by less than 1e-10 px^2 in all)
_LOGIT_FLOOR = -40.0


@lru_cache(maxsize=8)
def _basis(h: int, w: int) -> torch.Tensor:
    """(h*w, 6) float32 [1, x, y, x^2, x y, y^2] of the cells of an h x w map, x and y about the
    map's centre cell (small values: the moments below lose no precision in float32)."""
    y, x = np.mgrid[0:h, 0:w].reshape(2, -1).astype(np.float64)
    x, y = x - (w - 1) / 2, y - (h - 1) / 2
    return torch.from_numpy(np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1).astype(np.float32))


def ambiguity_covariance(response: torch.Tensor, valid: torch.Tensor | None, chosen: torch.Tensor, *,
                         tau: float, cell_px: float, exclude: float = 2.5) -> torch.Tensor:
    """Sigma_amb (N, 2, 2) float64 px^2 of the module docstring for maps `response` (N, H, W)
    (cosine or NCC, the units tau is in), `valid` (N, H, W) bool or None (NaN cells count as
    invalid too), `chosen` (N, 2) the chosen cell (x = column, y = row, map cells; may be
    fractional), `cell_px` image px per map cell. A map with no valid cell gives 0.

    P is set to 0 on the cells within `exclude` of the chosen one; the far cells' raw moments are
    then one matrix product with the cells' basis [1, x, y, x^2, xy, y^2], and the second moment
    about c follows from them."""
    n, h, w = response.shape
    if n == 0:
        return torch.zeros(0, 2, 2, dtype=torch.float64)
    C = response.detach().float().reshape(n, h * w)
    ok = ~torch.isnan(C) if valid is None else valid.reshape(n, h * w) & ~torch.isnan(C)
    logits = torch.where(ok, C, float("-inf"))
    top = logits.amax(dim=1, keepdim=True)
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))  # no valid cell: every P is 0
    P = logits.sub_(top).mul_(1.0 / tau).clamp_min_(_LOGIT_FLOOR).exp_().mul_(ok)  # invalid cells: 0
    P /= P.sum(dim=1, keepdim=True).clamp_min_(1e-30)
    c = chosen.detach().double().numpy()
    r = int(np.ceil(exclude))
    oy, ox = np.mgrid[-r:r + 1, -r:r + 1].reshape(2, -1)
    kx, ky = np.rint(c[:, :1]) + ox, np.rint(c[:, 1:]) + oy  # (n, (2r+1)^2): the block around c
    near = ((kx - c[:, :1]) ** 2 + (ky - c[:, 1:]) ** 2 <= exclude * exclude) & (kx >= 0) & (kx < w) & (ky >= 0) & (ky < h)
    rows, cols = np.nonzero(near)
    P[torch.from_numpy(rows), torch.from_numpy((ky * w + kx)[rows, cols].astype(np.int64))] = 0.0
    m0, mx, my, mxx, mxy, myy = (P @ _basis(h, w)).double().numpy().T
    cx, cy = c[:, 0] - (w - 1) / 2, c[:, 1] - (h - 1) / 2  # c in the basis' coordinates
    sxx = mxx - 2 * cx * mx + cx * cx * m0
    sxy = mxy - cx * my - cy * mx + cx * cy * m0
    syy = myy - 2 * cy * my + cy * cy * m0
    out = np.stack([np.stack([sxx, sxy], -1), np.stack([sxy, syy], -1)], -2) * cell_px ** 2
    return torch.from_numpy(out)
