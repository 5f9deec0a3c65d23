"""KITTI odometry: `sequences/NN/image_0/%06d.png`, `sequences/NN/calib.txt`, `poses/NN.txt`.

Accepted paths: the dataset root (holding `sequences/`, with `sequence="NN"`, or with a single
sequence that is then taken) or the sequence folder itself (its poses are looked for in
`../../poses/NN.txt`).

- Camera: the `P0:` row of `calib.txt` (3x4 projection, row-major) gives fx = P[0,0],
  fy = P[1,1], cx = P[0,2], cy = P[1,2]; no distortion (KITTI images are rectified); width and
  height from the first image.
- Timestamps: `times.txt` (s) when present, else frame index / 10 Hz (KITTI's rate).
- Ground truth: `poses/NN.txt`, `T_wc` of cam0 per frame (first = identity). When the file has
  fewer poses than there are images, the trailing frames get NaN (logged); more is an error.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from momentba_plugin.errors import DatasetError
from momentba_plugin.io.base import Sequence
from momentba_plugin.io.calibration import make_camera
from momentba_plugin.io.images import FrameReader, list_images, read_image
from momentba_plugin.io.textfile import read_lines, timestamps_or_rate
from momentba_plugin.io.trajectory import read_kitti

logger = logging.getLogger(__name__)
DEFAULT_RATE_HZ = 10.0


def _sequence_dir(root: Path, sequence) -> Path:
    """The sequence folder of a KITTI path (root + name, root with one sequence, or itself)."""
    if (root / "image_0").is_dir():
        return root
    seq_root = root / "sequences"
    if not seq_root.is_dir():
        raise DatasetError(f"not a KITTI odometry folder (no sequences/ or image_0/): {root}")
    available = sorted(p.name for p in seq_root.iterdir() if (p / "image_0").is_dir())
    if sequence is None:
        if len(available) != 1:
            raise DatasetError(f"{seq_root} holds sequences {available or '(none)'}: choose one with sequence=NN")
        sequence = available[0]
    seq_dir = seq_root / str(sequence)
    if not (seq_dir / "image_0").is_dir():
        raise DatasetError(f"KITTI sequence folder not found: {seq_dir / 'image_0'} (available: {available})")
    return seq_dir


def read_calib(path, row: str = "P0") -> tuple:
    """(fx, fy, cx, cy) from the `row` (e.g. 'P0') projection matrix of a KITTI `calib.txt`."""
    for number, fields in read_lines(path, "KITTI calibration"):
        if fields[0].rstrip(":") == row:
            if len(fields) != 13:
                raise DatasetError(f"{path}:{number}: '{row}:' needs 12 numbers, got {len(fields) - 1}")
            try:
                P = np.array([float(v) for v in fields[1:]]).reshape(3, 4)
            except ValueError:
                raise DatasetError(f"{path}:{number}: '{row}:' row has a field that is not a number") from None
            return P[0, 0], P[1, 1], P[0, 2], P[1, 2]
    raise DatasetError(f"KITTI calibration {path} has no '{row}:' row")


def _groundtruth(pose_path: Path, n: int):
    if not pose_path.is_file():
        return None
    T = read_kitti(pose_path)
    if len(T) > n:
        raise DatasetError(f"{pose_path} has {len(T)} poses but the sequence has only {n} images")
    if len(T) < n:
        logger.warning("%s has %d poses for %d images: the last %d frames have no ground truth",
                       pose_path, len(T), n, n - len(T))
        T = np.concatenate([T, np.full((n - len(T), 4, 4), np.nan)])
    return T


def load_kitti(path, sequence=None, grey=None) -> Sequence:
    """Load a KITTI odometry sequence (see the module docstring)."""
    seq_dir = _sequence_dir(Path(path), sequence)
    image_paths = list_images(seq_dir / "image_0")
    if not image_paths:
        raise DatasetError(f"no images in {seq_dir / 'image_0'}")
    height, width = read_image(image_paths[0], grey=None).shape[:2]
    fx, fy, cx, cy = read_calib(seq_dir / "calib.txt")
    camera = make_camera(seq_dir / "calib.txt", fx, fy, cx, cy, width, height)
    t, time_source = timestamps_or_rate(seq_dir / "times.txt", len(image_paths), DEFAULT_RATE_HZ)
    pose_path = seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt"
    groundtruth = _groundtruth(pose_path, len(image_paths))
    extra = {"gt_source": str(pose_path) if groundtruth is not None else None, "timestamps_source": time_source,
             "camera_source": str(seq_dir / "calib.txt")}
    return Sequence(name=seq_dir.name, format="kitti", camera=camera, timestamps=t,
                    loader=FrameReader(image_paths, t, grey=grey), groundtruth=groundtruth,
                    root=str(seq_dir), image_paths=[str(p) for p in image_paths], extra=extra)
