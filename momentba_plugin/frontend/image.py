"""Input images -> the one format every front-end works on: 2-D float32 grey in [0, 1].

Accepted: (H, W) or (H, W, 1|3|4) arrays of uint8 (/255), uint16 (/65535), bool, or float
(float images are taken as already in [0, 1] when their maximum is <= 1, else as 0..255).
Colour is converted with OpenCV's BGR weights (what `cv2.imread` gives; for RGB input the
difference in grey level is a few percent and does not matter to tracking).
"""
from __future__ import annotations

import cv2
import numpy as np

from momentba_plugin import checks
from momentba_plugin.errors import ConfigError

#: smallest side (px) a front-end accepts; below it no 3x3 neighbourhood / patch fits.
MIN_SIDE = 8


def to_grey_float32(image, name: str = "image") -> np.ndarray:
    """Return `image` as a C-contiguous (H, W) float32 array in [0, 1]; raise ConfigError otherwise."""
    if not isinstance(image, np.ndarray):
        raise ConfigError(f"{name}: expected a numpy array (H, W) or (H, W, C), got {type(image).__name__}")
    if image.ndim not in (2, 3):
        raise ConfigError(f"{name}: expected a 2-D grey or 3-D colour image, got shape {image.shape}")
    img = _as_float(image, name)
    if img.ndim == 3:
        channels = img.shape[2]
        if channels == 1:
            img = img[:, :, 0]
        elif channels in (3, 4):
            code = cv2.COLOR_BGR2GRAY if channels == 3 else cv2.COLOR_BGRA2GRAY
            img = cv2.cvtColor(np.ascontiguousarray(img), code)
        else:
            raise ConfigError(f"{name}: expected 1, 3 or 4 channels, got shape {image.shape}")
    if min(img.shape) < MIN_SIDE:
        raise ConfigError(f"{name}: image of shape {image.shape} is too small (each side must be >= {MIN_SIDE} px)")
    if not np.isfinite(img).all():
        raise ConfigError(f"{name}: image contains NaN or infinite values")
    return np.ascontiguousarray(img, dtype=np.float32)


def _as_float(img: np.ndarray, name: str) -> np.ndarray:
    if img.dtype == np.uint8:
        return img.astype(np.float32) * (1.0 / 255.0)
    if img.dtype == np.uint16:
        return img.astype(np.float32) * (1.0 / 65535.0)
    if img.dtype == np.bool_:
        return img.astype(np.float32)
    if np.issubdtype(img.dtype, np.floating):
        out = img.astype(np.float32, copy=False)
        if out.size and np.isfinite(out).any() and np.nanmax(out) > 1.0:
            out = out * (1.0 / 255.0)
        return out
    raise ConfigError(f"{name}: unsupported dtype {img.dtype} (expected uint8, uint16, bool or float)")


def check_points(name: str, pts, n: int | None = None, finite: bool = True) -> np.ndarray:
    """Pixel positions (N, 2) float64 (x = column, y = row, px); an empty input is a valid (0, 2).
    ConfigError naming `name` for a wrong dtype or shape (or a count other than n), and for NaN/inf
    unless ``finite`` is False."""
    return checks.real_array(pts, name, (2,), error=ConfigError, n=n, finite=finite, what="x = column, y = row, px")
