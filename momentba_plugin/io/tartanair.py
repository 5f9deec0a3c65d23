"""TartanAir: `image_left/%06d_left.png`, `pose_left.txt`, optional `depth_left/`.

Poses. `pose_left.txt` holds `tx ty tz qx qy qz qw` per frame: the left camera's body pose,
camera-to-world, in TartanAir's NED convention (body x forward, y right, z down; world x north,
y east, z down). They are converted once, here, to the OpenCV camera frame (x right, y down,
z forward) with the fixed axis permutation of tartanair_tools' `ned2cam`:

    P = [[0, 1, 0],        p_cam = P p_ned   (x_cam = y_ned, y_cam = z_ned, z_cam = x_ned)
         [0, 0, 1],
         [1, 0, 0]]        T_wc = P4 @ T_ned @ P4^T,   P4 = [[P, 0], [0, 1]]

applied on both sides: the camera frame becomes OpenCV's, and the world frame is re-expressed
in the same permuted axes (world x east, y down, z north), so the first camera's axes stay
close to the world's.

Depth (optional): `depth_left/%06d_left_depth.npy` (float32 metres, z-depth) or
`%06d_left_depth.png` (uint16 millimetres, 0 invalid).

Camera: TartanAir's fixed pinhole fx = fy = 320, cx = 320, cy = 240, 640x480, unless a
`camera.yaml` beside `image_left/` says otherwise. Timestamps: `times.txt` (one per line, s)
when present, else frame index / 10 Hz.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from momentba_plugin.errors import DatasetError
from momentba_plugin.io.base import Sequence
from momentba_plugin.io.calibration import camera_from_yaml, make_camera
from momentba_plugin.io.images import FrameReader, check_image_size
from momentba_plugin.io.textfile import timestamps_or_rate
from momentba_plugin.io.trajectory import read_poses_tq

#: NED body/world axes -> OpenCV camera axes (see the module docstring).
NED_TO_CAM = np.array([[0.0, 1.0, 0.0, 0.0],
                       [0.0, 0.0, 1.0, 0.0],
                       [1.0, 0.0, 0.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]])
DEFAULT_CAMERA = dict(fx=320.0, fy=320.0, cx=320.0, cy=240.0, width=640, height=480)
DEFAULT_RATE_HZ = 10.0


def ned_to_cam(T_ned: np.ndarray) -> np.ndarray:
    """TartanAir NED camera-to-world poses (..., 4, 4) -> OpenCV-frame `T_wc` (..., 4, 4)."""
    return NED_TO_CAM @ T_ned @ NED_TO_CAM.T


def _frame_files(folder: Path, suffix: str) -> list:
    return sorted(folder.glob(f"*{suffix}"))


def _depth_paths(root: Path, image_paths: list):
    """Depth file per frame (`.npy` preferred over `.png`), or None when there is no depth_left/."""
    depth_dir = root / "depth_left"
    if not depth_dir.is_dir():
        return None
    paths = []
    for image in image_paths:
        stem = image.name[: -len("_left.png")]
        candidates = [depth_dir / f"{stem}_left_depth{ext}" for ext in (".npy", ".png")]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise DatasetError(f"depth map for {image.name} not found: expected {candidates[0]} or {candidates[1]}")
        paths.append(found)
    return paths


def load_tartanair(path, grey=None) -> Sequence:
    """Load a TartanAir trajectory folder (see the module docstring)."""
    root = Path(path)
    image_paths = _frame_files(root / "image_left", "_left.png")
    if not image_paths:
        raise DatasetError(f"no images '*_left.png' in {root / 'image_left'}")
    yaml_path = root / "camera.yaml"
    camera = camera_from_yaml(yaml_path) if yaml_path.is_file() else make_camera("TartanAir defaults", **DEFAULT_CAMERA)
    check_image_size(image_paths[0], camera.width, camera.height)
    t, time_source = timestamps_or_rate(root / "times.txt", len(image_paths), DEFAULT_RATE_HZ)
    pose_path = root / "pose_left.txt"
    groundtruth = None
    if pose_path.is_file():
        T_ned = read_poses_tq(pose_path)
        if len(T_ned) != len(image_paths):
            raise DatasetError(f"{pose_path} has {len(T_ned)} poses but image_left/ has {len(image_paths)} images")
        groundtruth = ned_to_cam(T_ned)
    depth_paths = _depth_paths(root, image_paths)
    extra = {"gt_source": str(pose_path) if groundtruth is not None else None, "timestamps_source": time_source,
             "camera_source": str(yaml_path) if yaml_path.is_file() else "TartanAir defaults 320/320/320/240"}
    return Sequence(name=root.name, format="tartanair", camera=camera, timestamps=t,
                    loader=FrameReader(image_paths, t, depth_paths, grey=grey, depth_scale=1000.0),
                    groundtruth=groundtruth, root=str(root), image_paths=[str(p) for p in image_paths],
                    extra=extra)
