"""A plain folder of images with a `camera.yaml`.

Images: every `.png`/`.jpg`/... directly in the folder, or in its `images/` subfolder when the
folder itself holds none, sorted by file name. `camera.yaml` (fx, fy, cx, cy, width, height
[, distortion_model, distortion]) is required. Timestamps: `times.txt` (one per line, s) when
present, else frame index / `rate_hz` (default 10 Hz). Ground truth: `groundtruth.txt` (TUM,
`T_wc`) when present, each frame taking the nearest stamp within `max_diff` (s).
"""
from __future__ import annotations

from pathlib import Path

from momentba_plugin.errors import DatasetError
from momentba_plugin.io.base import Sequence
from momentba_plugin.io.calibration import camera_from_yaml
from momentba_plugin.io.images import FrameReader, check_image_size, list_images
from momentba_plugin.io.textfile import timestamps_or_rate
from momentba_plugin.io.trajectory import groundtruth_at, read_tum


def folder_images(root: Path) -> list:
    """Image files of a folder sequence: in the folder itself, else in `images/`."""
    images = list_images(root)
    if not images and (root / "images").is_dir():
        images = list_images(root / "images")
    return images


def load_folder(path, rate_hz: float = 10.0, max_diff: float = 0.02, grey=None) -> Sequence:
    """Load an image folder (see the module docstring)."""
    root = Path(path)
    image_paths = folder_images(root)
    if not image_paths:
        raise DatasetError(f"no images (.png, .jpg, ...) in {root} or {root / 'images'}")
    camera = camera_from_yaml(root / "camera.yaml")
    check_image_size(image_paths[0], camera.width, camera.height)
    t, time_source = timestamps_or_rate(root / "times.txt", len(image_paths), rate_hz)
    gt_path = root / "groundtruth.txt"
    groundtruth = None
    if gt_path.is_file():
        t_gt, T_gt = read_tum(gt_path)
        groundtruth = groundtruth_at(t, t_gt, T_gt, max_diff, gt_path)
    extra = {"gt_source": str(gt_path) if groundtruth is not None else None, "timestamps_source": time_source,
             "camera_source": str(root / "camera.yaml")}
    return Sequence(name=root.name, format="folder", camera=camera, timestamps=t,
                    loader=FrameReader(image_paths, t, grey=grey), groundtruth=groundtruth,
                    root=str(root), image_paths=[str(p) for p in image_paths], extra=extra)
