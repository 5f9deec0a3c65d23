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

import torch

from momentba_plugin.covariance.moments import outside_to_neg_inf


def ambiguity_covariance(response: torch.Tensor, valid: torch.Tensor | None, chosen: torch.Tensor, *,
                         tau: float, cell_px: float, exclude: float = 2.5) -> torch.Tensor:
    """Sigma_amb (N, 2, 2) float64 px^2 of the module docstring for maps `response` (N, H, W)
    (cosine or NCC, the units tau is in), `valid` (N, H, W) bool or None (NaN cells count as
    invalid too), `chosen` (N, 2) the chosen cell (x = column, y = row, map cells; may be
    fractional), `cell_px` image px per map cell. A map with no valid cell gives 0."""
    n, h, w = response.shape
    if n == 0:
        return torch.zeros(0, 2, 2, dtype=torch.float64)
    C = response.double()
    ok = ~torch.isnan(C) if valid is None else valid & ~torch.isnan(C)
    logits = outside_to_neg_inf(C / tau, ok)
    top = logits.amax(dim=(1, 2), keepdim=True)
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))  # all-invalid maps: P = 0
    P = torch.exp(logits - top)
    P = P / P.sum(dim=(1, 2), keepdim=True).clamp_min(1e-300)
    ys = torch.arange(h, dtype=torch.float64).view(1, h, 1)
    xs = torch.arange(w, dtype=torch.float64).view(1, 1, w)
    dx = xs - chosen[:, 0].double().view(n, 1, 1)
    dy = ys - chosen[:, 1].double().view(n, 1, 1)
    P = torch.where(dx * dx + dy * dy > exclude * exclude, P, torch.zeros_like(P))
    sxx = (P * dx * dx).sum(dim=(1, 2))
    sxy = (P * dx * dy).sum(dim=(1, 2))
    syy = (P * dy * dy).sum(dim=(1, 2))
    out = torch.stack([torch.stack([sxx, sxy], -1), torch.stack([sxy, syy], -1)], -2)
    return out * cell_px ** 2
