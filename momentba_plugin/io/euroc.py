"""EuRoC MAV (ASL layout): `mav0/<camera>/data.csv`, `data/<ns>.png`, `sensor.yaml`, ground truth.

Accepted paths: the dataset root (holding `mav0/`) or `mav0/` itself.

- Images: `data.csv` rows `timestamp_ns, filename`; timestamps become seconds (float(ns) / 1e9).
- Camera: `sensor.yaml` `intrinsics` [fu, fv, cu, cv], `resolution` [w, h], `distortion_model`
  (radial-tangential -> 'radtan', equidistant), `distortion_coefficients`, `T_BS` (camera to body).
- Ground truth: `mav0/state_groundtruth_estimate0/data.csv` (EuRoC csv) or, when absent,
  `groundtruth_tum.txt` there (TUM, seconds). Both are body poses `T_WB`; the camera pose is
  `T_WC = T_WB @ T_BS`, taken from the nearest ground-truth stamp within `gt_max_diff` (s); frames
  without one get NaN.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from momentba_plugin.errors import DatasetError, GeometryError
from momentba_plugin.geometry.lie import check_pose
from momentba_plugin.io.base import Sequence
from momentba_plugin.io.calibration import make_camera
from momentba_plugin.io.images import FrameReader, check_image_size
from momentba_plugin.io.textfile import read_file_list
from momentba_plugin.io.trajectory import groundtruth_at, read_euroc_csv, read_tum
from momentba_plugin.yamlfile import read_yaml

GT_FOLDER = "state_groundtruth_estimate0"
GT_FILES = ("data.csv", "groundtruth_tum.txt")
DISTORTION_MODELS = {"radial-tangential": "radtan", "radtan": "radtan", "equidistant": "equidistant",
                     "none": "none"}


def find_mav0(path) -> Path:
    """The `mav0` folder of a EuRoC path (the root holding it, or itself), or None."""
    path = Path(path)
    if path.name == "mav0" and path.is_dir():
        return path
    if (path / "mav0").is_dir():
        return path / "mav0"
    return None


def _load_sensor_yaml(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"EuRoC camera calibration not found: {path}")
    return read_yaml(path, "EuRoC camera calibration", error=DatasetError, mapping=True, opencv=True)


def _field(data: dict, key: str, length: int, path: Path) -> list:
    value = data.get(key)
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise DatasetError(f"{path}: field '{key}' must be a list of {length} numbers, got {value!r}")
    try:
        return [float(v) for v in value]
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: field '{key}' must hold numbers, got {value!r}") from None


def read_sensor_yaml(path) -> tuple:
    """EuRoC `sensor.yaml` -> (PinholeCamera, T_BS (4, 4) camera-to-body)."""
    path = Path(path)
    data = _load_sensor_yaml(path)
    fx, fy, cx, cy = _field(data, "intrinsics", 4, path)
    width, height = _field(data, "resolution", 2, path)
    model_name = str(data.get("distortion_model", "none"))
    if model_name not in DISTORTION_MODELS:
        raise DatasetError(f"{path}: distortion_model {model_name!r} not supported, expected one of "
                           f"{', '.join(DISTORTION_MODELS)}")
    model = DISTORTION_MODELS[model_name]
    dist = () if model == "none" else tuple(data.get("distortion_coefficients") or ())
    camera = make_camera(path, fx, fy, cx, cy, int(width), int(height), model=model, dist=dist)
    t_bs = data.get("T_BS")
    if not isinstance(t_bs, dict):
        raise DatasetError(f"{path}: field 'T_BS' (camera-to-body 4x4 with rows, cols, data) is missing")
    T_BS = np.array(_field(t_bs, "data", 16, path)).reshape(4, 4)
    try:
        check_pose(T_BS, f"{path}: T_BS", atol=1e-5)
    except GeometryError as exc:  # a bad matrix in this file is a dataset problem
        raise DatasetError(str(exc)) from exc
    return camera, T_BS


def _read_groundtruth(gt_dir: Path):
    """(timestamps, T_WB, path) from the first ground-truth file present, or None."""
    for name in GT_FILES:
        path = gt_dir / name
        if path.is_file():
            t, T = read_euroc_csv(path) if name.endswith(".csv") else read_tum(path)
            return t, T, path
    return None


def load_euroc(path, camera: str = "cam0", gt_max_diff: float = 0.005, grey=None) -> Sequence:
    """Load a EuRoC sequence (see the module docstring). `camera`: 'cam0' or 'cam1'."""
    mav0 = find_mav0(path)
    if mav0 is None:
        raise DatasetError(f"not a EuRoC folder (no mav0/): {path}")
    cam_dir = mav0 / camera
    if not cam_dir.is_dir():
        raise DatasetError(f"EuRoC camera folder not found: {cam_dir}")
    cam, T_BS = read_sensor_yaml(cam_dir / "sensor.yaml")
    t, image_paths = read_file_list(cam_dir / "data.csv", "EuRoC image list", cam_dir / "data", stamp_divisor=1e9,
                                    layout="timestamp_ns,filename")
    check_image_size(image_paths[0], cam.width, cam.height)
    extra = {"T_BS": T_BS, "camera_source": str(cam_dir / "sensor.yaml"), "gt_source": None}
    gt = _read_groundtruth(mav0 / GT_FOLDER)
    groundtruth = None
    if gt is not None:
        t_gt, T_WB, gt_path = gt
        groundtruth = groundtruth_at(t, t_gt, T_WB @ T_BS, gt_max_diff, gt_path)
        extra["gt_source"] = str(gt_path)
    root = mav0.parent
    return Sequence(name=root.name, format="euroc", camera=cam, timestamps=t,
                    loader=FrameReader(image_paths, t, grey=grey), groundtruth=groundtruth,
                    root=str(root), image_paths=[str(p) for p in image_paths], extra=extra)
