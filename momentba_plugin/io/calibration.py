"""Cameras read from dataset files: a bad calibration is a `DatasetError` naming the file.

`PinholeCamera` reports invalid values as ConfigError (it also reads user configs); inside a
dataset folder the same problem is a dataset problem, so loaders build cameras through here.
"""
from __future__ import annotations

from pathlib import Path

from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.geometry.camera import PinholeCamera


def camera_from_yaml(path) -> PinholeCamera:
    """PinholeCamera from a `camera.yaml` (fx, fy, cx, cy, width, height[, distortion_model,
    distortion]); DatasetError naming the file when it is missing or invalid."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"camera file not found: {path} (expected fx, fy, cx, cy, width, height)")
    try:
        return PinholeCamera.from_yaml(path)
    except ConfigError as exc:
        raise DatasetError(str(exc)) from None


def make_camera(source, fx, fy, cx, cy, width, height, model: str = "none", dist=()) -> PinholeCamera:
    """PinholeCamera from values read out of `source` (a file); DatasetError naming it when invalid."""
    try:
        return PinholeCamera(fx, fy, cx, cy, width, height, model=model, dist=dist, source=str(source))
    except ConfigError as exc:
        raise DatasetError(str(exc)) from None
