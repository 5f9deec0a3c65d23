"""TUM RGB-D: `rgb.txt`, `groundtruth.txt`, optional `depth.txt`, camera from `camera.yaml` or defaults.

- Images: `rgb.txt` rows `timestamp filename` (s, path relative to the sequence folder).
- Ground truth: `groundtruth.txt` (TUM, `T_wc` of the RGB camera), each frame taking the pose
  of the nearest stamp within `max_diff` (s, default 0.02 like the TUM tools / evo); NaN otherwise.
- Depth (optional): `depth.txt` rows `timestamp filename`, uint16 PNG with factor 5000 (1 m =
  5000), each frame taking the nearest depth image within `max_diff`; frames without get None.
- Camera: `camera.yaml` beside `rgb.txt` when present; otherwise TUM's published calibration
  for the Kinect the folder name points to ('freiburg1'/'fr1', 'freiburg2'/'fr2', 'freiburg3'/'fr3'),
  see `TUM_CAMERAS` (the images are not undistorted: radtan k1 k2 p1 p2 k3); otherwise a DatasetError.
"""
from __future__ import annotations

import re
from pathlib import Path

from momentba_plugin.errors import DatasetError
from momentba_plugin.io.base import Sequence
from momentba_plugin.io.calibration import camera_from_yaml, make_camera
from momentba_plugin.io.images import FrameReader, check_image_size
from momentba_plugin.io.textfile import read_file_list
from momentba_plugin.io.trajectory import groundtruth_at, match_nearest, read_tum

#: TUM RGB-D colour-camera calibration (vision.in.tum.de/data/datasets/rgbd-dataset/file_formats).
TUM_CAMERAS = {
    "fr1": dict(fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480, model="radtan",
                dist=(0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": dict(fx=520.9, fy=521.0, cx=325.1, cy=249.7, width=640, height=480, model="radtan",
                dist=(0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": dict(fx=535.4, fy=539.2, cx=320.1, cy=247.6, width=640, height=480),
}
DEPTH_FACTOR = 5000.0


def tum_camera(root: Path):
    """Camera of a TUM sequence folder: camera.yaml, else the defaults its name points to."""
    yaml_path = root / "camera.yaml"
    if yaml_path.is_file():
        return camera_from_yaml(yaml_path), str(yaml_path)
    match = re.search(r"(?:freiburg|fr)([123])", root.name.lower())
    if match is None:
        raise DatasetError(f"TUM RGB-D camera unknown: no {yaml_path} and the folder name '{root.name}' names "
                           "no Kinect (freiburg1/2/3 or fr1/2/3)")
    key = f"fr{match.group(1)}"
    return make_camera(f"TUM {key} defaults", **TUM_CAMERAS[key]), f"TUM {key} defaults"


def load_tum(path, max_diff: float = 0.02, grey=None) -> Sequence:
    """Load a TUM RGB-D sequence folder (see the module docstring)."""
    root = Path(path)
    t, image_paths = read_file_list(root / "rgb.txt", "TUM image list", root)
    camera, camera_source = tum_camera(root)
    check_image_size(image_paths[0], camera.width, camera.height)
    gt_path = root / "groundtruth.txt"
    groundtruth = None
    if gt_path.is_file():
        t_gt, T_gt = read_tum(gt_path)
        groundtruth = groundtruth_at(t, t_gt, T_gt, max_diff, gt_path)
    depth_paths = None
    if (root / "depth.txt").is_file():
        t_depth, files = read_file_list(root / "depth.txt", "TUM depth list", root)
        idx_frame, idx_depth = match_nearest(t, t_depth, max_diff)
        depth_paths = [None] * len(t)
        for i, j in zip(idx_frame, idx_depth):
            depth_paths[i] = files[j]
    extra = {"gt_source": str(gt_path) if groundtruth is not None else None, "camera_source": camera_source}
    return Sequence(name=root.name, format="tum", camera=camera, timestamps=t,
                    loader=FrameReader(image_paths, t, depth_paths, grey=grey, depth_scale=DEPTH_FACTOR),
                    groundtruth=groundtruth, root=str(root), image_paths=[str(p) for p in image_paths],
                    extra=extra)
