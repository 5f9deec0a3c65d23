"""Gaussian image pyramids. Level l has pixel (i, j) at level-0 pixel (2^l i, 2^l j) (cv2.pyrDown's
alignment), so a level-0 point x is x / 2^l at level l."""
from __future__ import annotations

import cv2


def build_pyramid(grey, levels: int) -> list:
    """[level 0 (the image), level 1, ...] with at most `levels` entries; stops before a side < 16 px."""
    out = [grey]
    while len(out) < levels and min(out[-1].shape) >= 32:
        out.append(cv2.pyrDown(out[-1]))
    return out
