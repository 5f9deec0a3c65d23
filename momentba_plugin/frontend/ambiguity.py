"""Second-best peak of response maps: the similarity analogue of Lowe's / ORB's ratio test.

A match is ambiguous when the response map has another local maximum, away from the chosen peak,
that is almost as high (repeated texture, a long edge, a blank wall). `second_peak` returns that
maximum's value; `SimilarityTracker` rejects a track when it comes within tau * ln(min_peak_ratio)
of the peak (TrackerOptions.min_peak_ratio).
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import torch

_KERNEL = np.ones((3, 3), np.uint8)


@lru_cache(maxsize=8)
def _disc(radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(dy, dx) int64 offsets of the cells within `radius` (Euclidean) of a cell."""
    r = int(np.floor(radius))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    inside = dy ** 2 + dx ** 2 <= radius ** 2
    return dy[inside], dx[inside]


def second_peak(response: torch.Tensor, valid: torch.Tensor | None = None, exclude: float = 2.5) -> torch.Tensor:
    """Value (N,) of the highest local maximum (3x3) of each map (N, H, W) farther than `exclude`
    cells (Euclidean) from the map's argmax; -inf where there is none. Cells outside `valid` and
    NaN cells are ignored. Units: those of the response (cosine for `learned`, NCC for `ncc`).
    (numpy + cv2.dilate on CPU: several times faster than torch's max_pool2d for these shapes.)"""
    n, h, w = response.shape
    if n == 0:
        return response.new_zeros(0)
    C = np.full((n, h + 1, w), -np.inf, np.float32)  # one -inf row below each map: maps stacked for cv2
    body = C[:, :h]
    body[...] = response.detach().cpu().numpy()
    drop = np.isnan(body)
    if valid is not None:
        drop |= ~valid.cpu().numpy()
    np.copyto(body, -np.inf, where=drop)
    flat = C.reshape(n * (h + 1), w)
    best = C.reshape(n, (h + 1) * w).argmax(1)  # the -inf rows never win; index in the (h + 1) x w layout
    np.copyto(flat, -np.inf, where=flat < cv2.dilate(flat, _KERNEL))  # only local maxima keep their value
    others = C.reshape(n, (h + 1) * w)
    dy, dx = _disc(float(exclude))
    rows = (best // w)[:, None] + dy
    cols = (best % w)[:, None] + dx
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    cells = np.where(inside, rows * w + cols, best[:, None])  # offsets off the map: the argmax itself
    others[np.arange(n)[:, None], cells] = -np.inf
    return torch.from_numpy(others.max(1)).to(response.dtype)
