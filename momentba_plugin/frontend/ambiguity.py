"""Second-best peak of response maps: the similarity analogue of Lowe's / ORB's ratio test.

A match is ambiguous when the response map has another local maximum, away from the chosen peak,
that is almost as high (repeated texture, a long edge, a blank wall). `second_peak` returns that
maximum's value; `SimilarityTracker` rejects a track when it comes within tau * ln(min_peak_ratio)
of the peak (TrackerOptions.min_peak_ratio). `ambiguous` answers that question directly, looking
only at the cells within the margin of the peak (few, on a map worth tracking): 5.9 instead of
13.8 ms for 1000 41x41 maps (one measurement, quiet machine); both give the same answer (tested).
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import torch

from momentba_plugin.covariance.peak import argmax_2d
from momentba_plugin.frontend import fastcorr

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


def ambiguous(response: torch.Tensor, valid: torch.Tensor | None, margin: float, exclude: float = 2.5,
              rows: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: `peak - second_peak(response, valid, exclude) < margin`, where peak is each map's
    maximum over its valid cells; margin in response units (the tracker's tau * ln ratio). Maps with
    a NaN in a valid cell are not for this test (the covariance step flags them NAN). rows: test only
    the maps response[rows] (M,) (returns (M,)).

    Only cells above peak - margin can make a map ambiguous, so those are found in one comparison
    and tested for being a 3x3 local maximum outside the `exclude` disc around the argmax. Where the
    compiled kernel runs (frontend.fastcorr; CPU float32 maps with a mask), it does the same per map
    without copying the chosen ones.
    """
    if (valid is not None and fastcorr.available() and response.dtype == torch.float32
            and response.device.type == "cpu" and not response.requires_grad):
        chosen = np.arange(response.shape[0]) if rows is None else np.asarray(rows)
        return fastcorr.ambiguous(response.numpy(), valid.numpy(), chosen, margin, exclude)
    if rows is not None:
        response, valid = response[rows], (None if valid is None else valid[rows])
    n, h, w = response.shape
    if n == 0:
        return np.zeros(0, bool)
    best_t, peak_t = argmax_2d(response, valid)
    best, peak = best_t.numpy(), peak_t.numpy().astype(np.float32)
    C = response.detach().cpu().numpy()
    V = None if valid is None else valid.cpu().numpy()

    def values(m, y, x):  # C at (m, y, x), -inf outside the map, outside valid or NaN
        inside = (y >= 0) & (y < h) & (x >= 0) & (x < w)
        out = np.full(len(m), -np.inf, np.float32)
        mi, yi, xi = m[inside], y[inside], x[inside]
        v = C[mi, yi, xi]
        ok = ~np.isnan(v) if V is None else (V[mi, yi, xi] & ~np.isnan(v))
        out[np.flatnonzero(inside)[ok]] = v[ok]
        return out

    loose = peak - np.float32(margin) - np.float32(1e-6) * (1.0 + np.abs(peak))  # rounding slack
    m, y, x = np.nonzero(C > loose[:, None, None])  # NaN never passes
    value = values(m, y, x)
    far = (y - best[m] // w) ** 2 + (x - best[m] % w) ** 2 > exclude ** 2
    hit = far & np.isfinite(value) & ((peak[m] - value) < np.float32(margin))  # exactly `peak - second < margin`
    m, y, x, value = m[hit], y[hit], x[hit], value[hit]
    is_max = np.ones(len(m), bool)
    for dy in (-1, 0, 1):  # a 3x3 local maximum: no neighbour (valid, inside the map) is higher
        for dx in (-1, 0, 1):
            if dy or dx:
                is_max &= value >= values(m, y + dy, x + dx)
    out = np.zeros(n, bool)
    out[m[is_max]] = True
    return out
