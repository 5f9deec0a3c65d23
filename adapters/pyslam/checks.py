"""Checks of what pyslam hands the adapters (images, masks, keypoints, descriptors).

pyslam passes numpy arrays straight from its datasets and frames; a wrong shape or a NaN would
otherwise surface deep inside torch or OpenCV as a bare traceback, or as a silent NaN pose. Each
check raises `ConfigError` naming the argument (``what``) and what was expected.
"""
from __future__ import annotations

import numpy as np

from momentba_plugin.errors import ConfigError


def image_shape(image, what: str) -> tuple:
    """(H, W) of a grey (H, W) or colour (H, W, C) numpy image; ConfigError otherwise."""
    if not isinstance(image, np.ndarray):
        raise ConfigError(f"{what}: expected a numpy image (H, W) or (H, W, C), got {type(image).__name__}")
    if image.ndim not in (2, 3) or image.shape[0] == 0 or image.shape[1] == 0:
        raise ConfigError(f"{what}: expected a non-empty image (H, W) or (H, W, C), got shape {image.shape}")
    return int(image.shape[0]), int(image.shape[1])


def keypoint_array(kps, what: str) -> np.ndarray:
    """Keypoints as (N, 2) float64 pixels (u, v): from an (N, 2) / (N, 1, 2) array or a list of
    cv2.KeyPoint; every coordinate finite."""
    if kps is None:
        raise ConfigError(f"{what}: expected keypoints (N, 2) px, got None")
    if len(kps) and hasattr(kps[0], "pt"):
        kps = [kp.pt for kp in kps]
    arr = np.asarray(kps, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 2))
    if arr.ndim == 3 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ConfigError(f"{what}: expected keypoints of shape (N, 2) px, got {np.shape(kps)}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ConfigError(f"{what}: {int(bad.sum())} of {len(arr)} keypoints are not finite "
                          f"(first: row {int(np.flatnonzero(bad)[0])}, {arr[bad][0].tolist()})")
    return arr


def mask_array(mask, shape: tuple, what: str):
    """A detection/tracking mask as (H, W) bool (non-zero = allowed), or None; it must match the image."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] == 1:
        m = m[:, :, 0]
    if m.shape != tuple(shape):
        raise ConfigError(f"{what}: expected a mask of the image's shape {tuple(shape)}, got {m.shape}")
    return m > 0


def descriptor_array(des, what: str) -> np.ndarray:
    """Descriptors as (N, D) float32 with finite entries ((0, 0) when there are none)."""
    if des is None:
        return np.zeros((0, 0), np.float32)
    arr = np.asarray(des, dtype=np.float32)
    if arr.size == 0:
        return arr.reshape(0, arr.shape[-1] if arr.ndim == 2 else 0)
    if arr.ndim != 2:
        raise ConfigError(f"{what}: expected descriptors of shape (N, D), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ConfigError(f"{what}: descriptors contain NaN or infinite values "
                          f"({int((~np.isfinite(arr).all(axis=1)).sum())} of {len(arr)} rows)")
    return arr
