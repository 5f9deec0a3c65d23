"""Second-best peak of response maps: the similarity analogue of Lowe's / ORB's ratio test.

A match is ambiguous when the response map has another local maximum, away from the chosen peak,
that is almost as high (repeated texture, a long edge, a blank wall). `second_peak` returns that
maximum's value; `SimilarityTracker` rejects a track when it comes within `peak_margin` of the
peak (TrackerOptions.peak_margin).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def second_peak(response: torch.Tensor, valid: torch.Tensor | None = None, exclude: float = 2.5) -> torch.Tensor:
    """Value (N,) of the highest local maximum (3x3) of each map (N, H, W) farther than `exclude`
    cells (Euclidean) from the map's argmax; -inf where there is none. Cells outside `valid` are
    ignored. Units: those of the response (cosine for `learned`, NCC for `ncc`)."""
    n, h, w = response.shape
    if n == 0:
        return response.new_zeros(0)
    C = response if valid is None else torch.where(valid, response, torch.full_like(response, -torch.inf))
    C = torch.nan_to_num(C, nan=-torch.inf)
    pooled = F.max_pool2d(C[:, None], 3, stride=1, padding=1)[:, 0]
    is_max = (C >= pooled) & torch.isfinite(C)
    best = C.flatten(1).argmax(1)
    by, bx = (best // w).to(C.dtype), (best % w).to(C.dtype)
    ys = torch.arange(h, dtype=C.dtype)[None, :, None]
    xs = torch.arange(w, dtype=C.dtype)[None, None, :]
    far = (ys - by[:, None, None]) ** 2 + (xs - bx[:, None, None]) ** 2 > exclude ** 2
    others = torch.where(is_max & far, C, torch.full_like(C, -torch.inf))
    return others.flatten(1).max(1).values
