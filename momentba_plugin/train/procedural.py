"""Procedural grey images for descriptor training: shapes, lines, smooth noise, stripes and flat
regions, so the network sees corners, edges, repetitive and texture-less areas. Deterministic in
the generator passed in. Float32 (H, W) in [0, 1]."""
from __future__ import annotations

import cv2
import numpy as np


def procedural_image(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    img = _smooth_noise(rng, height, width) * rng.uniform(0.1, 0.5) + rng.uniform(0.2, 0.6)
    for _ in range(int(rng.integers(8, 30))):
        kind = rng.integers(0, 4)
        level = float(rng.uniform(0, 1))
        if kind == 0:
            pts = _random_polygon(rng, height, width)
            cv2.fillPoly(img, [pts], level)
        elif kind == 1:
            centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            axes = (int(rng.integers(3, width // 4)), int(rng.integers(3, height // 4)))
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, level, -1)
        elif kind == 2:
            p0 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            p1 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.line(img, p0, p1, level, int(rng.integers(1, 5)))
        else:
            _paste_stripes(rng, img, level)
    sigma = float(rng.uniform(0.3, 1.5))
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _smooth_noise(rng, height, width):
    out = np.zeros((height, width), np.float32)
    for cells in (4, 16, 64):
        small = rng.standard_normal((max(2, height * cells // width), cells)).astype(np.float32)
        out += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) / np.sqrt(cells)
    return out / (np.abs(out).max() + 1e-6)


def _random_polygon(rng, height, width):
    centre = rng.uniform([0, 0], [width, height])
    n = int(rng.integers(3, 7))
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    radii = rng.uniform(5, min(height, width) / 4, n)
    pts = centre + np.stack([np.cos(angles), np.sin(angles)], 1) * radii[:, None]
    return pts.astype(np.int32)


def _paste_stripes(rng, img, level):
    """A rectangle of periodic stripes or a checkerboard (repetitive texture)."""
    height, width = img.shape
    h = int(rng.integers(10, height // 2))
    w = int(rng.integers(10, width // 2))
    y0 = int(rng.integers(0, height - h))
    x0 = int(rng.integers(0, width - w))
    period = float(rng.uniform(4, 16))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if rng.uniform() < 0.5:
        theta = rng.uniform(0, np.pi)
        pattern = np.sin(2 * np.pi * (xx * np.cos(theta) + yy * np.sin(theta)) / period) > 0
    else:
        pattern = ((xx // period + yy // period) % 2) > 0
    img[y0:y0 + h, x0:x0 + w] = np.where(pattern, level, 1.0 - level)
