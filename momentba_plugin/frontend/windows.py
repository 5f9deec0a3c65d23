"""Many small square windows cut from one map in a single copy (no per-cell index arithmetic).

A window of N keypoints at once is an advanced index into a strided view of a padded copy of the
map; that copies whole rows and is 10-30x faster on CPU than gathering the N*s*s cells by index
(torch advanced indexing, np.take). Used by the NCC maps (grey image, patch norms) and the learned
correlation (descriptor maps, channels last).
"""
from __future__ import annotations

import cv2
import numpy as np
from numpy.lib.stride_tricks import as_strided

from momentba_plugin.errors import ConfigError


class PaddedMap:
    """A map (H, W) or (H, W, C) with a border of `pad` cells on each side, grown on demand.

    mode 'edge': the border repeats the edge cells, so a window equals indexing with every
    coordinate clipped to the map; 'zero': the border is 0.
    """

    def __init__(self, array: np.ndarray, mode: str):
        if mode not in ("edge", "zero"):
            raise ConfigError(f"PaddedMap mode {mode!r}: expected 'edge' or 'zero'")
        self.array = np.ascontiguousarray(array)
        self.mode = mode
        self.pad = 0
        self.padded = self.array

    def _grow(self, size: int) -> None:
        self.pad = max(size, 2 * self.pad)
        border = cv2.BORDER_REPLICATE if self.mode == "edge" else cv2.BORDER_CONSTANT
        padded = cv2.copyMakeBorder(self.array, *(4 * [self.pad]), border, value=0)
        self.padded = padded.reshape(padded.shape[:2] + self.array.shape[2:])  # cv2 drops a channel axis of 1

    def windows(self, origin: np.ndarray, size: int) -> np.ndarray:
        """(N, size, size, *C) copies of the map at rows origin[:, 1] + [0, size) and columns
        origin[:, 0] + [0, size) (origin (N, 2) int (x, y), may lie anywhere).

        With pad >= size, a window that starts beyond the border is moved onto it; every position
        it covers is outside the map, so for 'edge' it is the same as clipping each coordinate and
        for 'zero' it is all zeros, as without the move."""
        if self.pad < size:
            self._grow(size)
        a = self.padded
        Hp, Wp = a.shape[:2]
        x = np.clip(origin[:, 0] + self.pad, 0, Wp - size)
        y = np.clip(origin[:, 1] + self.pad, 0, Hp - size)
        s0, s1 = a.strides[:2]
        view = as_strided(a, (Hp - size + 1, Wp - size + 1, size, size) + a.shape[2:],
                          (s0, s1, s0, s1) + a.strides[2:], writeable=False)
        return view[y, x]
