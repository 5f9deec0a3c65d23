"""Image and depth-map files, read lazily frame by frame.

`read_image` returns uint8 grey (H, W) or RGB (H, W, 3); `read_unchanged` the file's own pixels (as
OpenCV decodes them: BGR order); `read_depth` returns float32 metres with 0 where invalid. `FrameReader` is the `Sequence.loader` every file-based dataset uses.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence as TypingSequence

import cv2
import numpy as np

from momentba_plugin.errors import DatasetError
from momentba_plugin.io.base import Frame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")


def read_unchanged(path, what: str = "image") -> np.ndarray:
    """The file's pixels as OpenCV decodes them (dtype, channels and BGR order kept). Raises
    DatasetError naming the file (`what` says which kind) when it is missing, empty or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{what} not found: {path}")
    if path.stat().st_size == 0:
        raise DatasetError(f"{what} is empty (0 bytes): {path}")
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None or data.size == 0:
        raise DatasetError(f"{what} cannot be decoded (corrupt or not an image): {path}")
    return data


def _to_uint8(img: np.ndarray, path: Path) -> np.ndarray:
    """uint8 as is; uint16 scaled by 255/65535 (full range); anything else is an error."""
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return np.round(img.astype(np.float32) * (255.0 / 65535.0)).astype(np.uint8)
    raise DatasetError(f"image {path} has pixel type {img.dtype}, expected 8- or 16-bit integers")


def read_image(path, grey: Optional[bool] = True) -> np.ndarray:
    """Read an image file as uint8: grey (H, W) when `grey` is True, RGB (H, W, 3) when False,
    the file's own channels (grey stays grey, colour becomes RGB) when None. An alpha channel
    is dropped. Raises DatasetError naming the file when it is missing, empty or corrupt."""
    path = Path(path)
    img = _to_uint8(read_unchanged(path, "image"), path)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
        img = cv2.cvtColor(img, code)
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if grey else img
    return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if grey is False else img


def read_depth(path, scale: float = 1000.0) -> np.ndarray:
    """Depth map in metres, float32 (H, W), 0 where invalid.

    `.npy`: float metres as stored (TartanAir); non-finite or negative values become 0.
    Images (`.png`...): uint16 divided by `scale` (1000 for millimetres, 5000 for TUM RGB-D).
    """
    path = Path(path)
    if path.suffix == ".npy":
        if not path.is_file():
            raise DatasetError(f"depth map not found: {path}")
        try:
            depth = np.load(path).astype(np.float32)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"depth map cannot be read: {path}: {exc}") from exc
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    else:
        raw = read_unchanged(path, "depth map")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise DatasetError(f"depth map {path} is {raw.dtype} with shape {raw.shape}, expected one "
                               f"channel of uint16 (depth x {scale:g})")
        depth = raw.astype(np.float32) / np.float32(scale)
    if depth.ndim != 2:
        raise DatasetError(f"depth map {path} has shape {depth.shape}, expected (H, W)")
    return depth


def list_images(folder) -> list:
    """Image files directly inside `folder` (by suffix), sorted by name."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def check_image_size(path, width: int, height: int) -> None:
    """DatasetError unless the image at `path` is `width` x `height` pixels."""
    h, w = read_image(path, grey=None).shape[:2]
    if (w, h) != (int(width), int(height)):
        raise DatasetError(f"image {path} is {w}x{h} pixels but the camera says {int(width)}x{int(height)}")


class FrameReader:
    """Callable `i -> Frame` reading image (and depth) i from disk only when asked.

    image_paths, timestamps (s) and optional depth_paths (None entries for frames without depth)
    are aligned one-to-one. `grey` as in `read_image`; `depth_scale` as in `read_depth`.
    """

    def __init__(self, image_paths: TypingSequence, timestamps: np.ndarray,
                 depth_paths: Optional[TypingSequence] = None, grey: Optional[bool] = None,
                 depth_scale: float = 1000.0):
        self.image_paths = [str(p) for p in image_paths]
        self.timestamps = np.asarray(timestamps, dtype=np.float64)
        self.depth_paths = None if depth_paths is None else [None if p is None else str(p) for p in depth_paths]
        self.grey = grey
        self.depth_scale = depth_scale

    def images_only(self) -> "FrameReader":
        """The same reader without the depth maps (`Sequence.images_only`)."""
        return FrameReader(self.image_paths, self.timestamps, None, self.grey, self.depth_scale)

    def __call__(self, i: int) -> Frame:
        depth_path = None if self.depth_paths is None else self.depth_paths[i]
        return Frame(
            timestamp=float(self.timestamps[i]),
            image=read_image(self.image_paths[i], grey=self.grey),
            depth=None if depth_path is None else read_depth(depth_path, self.depth_scale),
            index=i,
            path=self.image_paths[i],
        )
