"""Trajectory files: TUM, KITTI and EuRoC-csv readers and writers, and timestamp association.

All poses are `T_wc` (camera, or body, to world), (N, 4, 4) float64; timestamps in seconds.

- TUM: ``timestamp tx ty tz qx qy qz qw`` per line (quaternion w last).
- KITTI: the first 3 rows of ``T_wc`` flattened row-major, 12 numbers per line, no timestamps.
- EuRoC csv: ``timestamp_ns, px, py, pz, qw, qx, qy, qz, ...`` (w first, extra columns ignored).

Lines starting with '#' and blank lines are skipped. A malformed line, a non-finite value, a zero
or clearly non-unit quaternion (|q| off 1 by more than `QUAT_NORM_TOL`; smaller deviations are
normalised), a rotation that is not orthonormal, or timestamps that decrease raise
`DatasetError` with the file and line number.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from momentba_plugin.errors import DatasetError, GeometryError
from momentba_plugin.geometry.lie import check_pose, is_valid_pose, pose_from_tq, pose_to_tq
from momentba_plugin.io.textfile import first_bad_row, first_data_line, read_table

logger = logging.getLogger(__name__)

#: Largest accepted deviation of a quaternion's norm from 1 (text files round to ~6 digits).
QUAT_NORM_TOL = 1e-2
#: Largest accepted entry of R^T R - I (and of det R - 1) for rotations read from KITTI files.
ROTATION_TOL = 1e-4

TRAJECTORY_FORMATS = ("tum", "kitti", "euroc")
_TUM_LAYOUT = "timestamp tx ty tz qx qy qz qw"
_KITTI_LAYOUT = "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz"
_EUROC_LAYOUT = "timestamp_ns, px, py, pz, qw, qx, qy, qz[, ...]"


# --------------------------------------------------------------------------------------------------
# Validation shared by the readers
# --------------------------------------------------------------------------------------------------
def _fail_at(path, lines: np.ndarray, k: int, problem: str):
    raise DatasetError(f"{path}:{int(lines[k])}: {problem}")


def _check_finite(path, values: np.ndarray, lines: np.ndarray) -> None:
    k = first_bad_row(np.isfinite(values).all(axis=1))
    if k is not None:
        _fail_at(path, lines, k, "pose has a NaN or infinite value")


def _check_timestamps(path, t: np.ndarray, lines: np.ndarray) -> None:
    """Timestamps must not decrease; repeated ones (seen in real files, e.g. evo's V102.txt) are
    kept with a warning."""
    step = np.diff(t)
    k = first_bad_row(step >= 0)
    if k is not None:
        _fail_at(path, lines, k + 1, f"timestamp {float(t[k + 1])!r} is earlier than the previous row's "
                                     f"{float(t[k])!r}; timestamps must not decrease")
    repeats = int(np.sum(step == 0))
    if repeats:
        logger.warning("%s: %d repeated timestamp(s) (first at line %d)", path, repeats,
                       int(lines[np.flatnonzero(step == 0)[0] + 1]))


def _poses_from_tq(path, t_xyz: np.ndarray, q_xyzw: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """Poses from translations and quaternions, rejecting zero / non-unit quaternions by line."""
    norm = np.linalg.norm(q_xyzw, axis=1)
    k = first_bad_row(np.abs(norm - 1.0) <= QUAT_NORM_TOL)
    if k is not None:
        what = "zero quaternion" if norm[k] == 0 else f"quaternion norm {norm[k]:.6g} is not 1"
        _fail_at(path, lines, k, f"{what} (expected a unit quaternion within {QUAT_NORM_TOL})")
    return pose_from_tq(t_xyz, q_xyzw / norm[:, None])


def _check_rotations(path, T: np.ndarray, lines: np.ndarray) -> None:
    k = first_bad_row(is_valid_pose(T, atol=ROTATION_TOL))
    if k is not None:
        _fail_at(path, lines, k, f"rotation part is not orthonormal with det +1 (tolerance {ROTATION_TOL})")


# --------------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------------
def read_tum(path) -> Tuple[np.ndarray, np.ndarray]:
    """TUM file -> (timestamps (N,) s, T_wc (N, 4, 4))."""
    values, lines = read_table(path, columns=8, what="TUM trajectory", layout=_TUM_LAYOUT)
    _check_finite(path, values, lines)
    _check_timestamps(path, values[:, 0], lines)
    return values[:, 0].copy(), _poses_from_tq(path, values[:, 1:4], values[:, 4:8], lines)


def read_poses_tq(path) -> np.ndarray:
    """File of `tx ty tz qx qy qz qw` rows without timestamps (TartanAir) -> poses (N, 4, 4)."""
    values, lines = read_table(path, columns=7, what="pose file", layout="tx ty tz qx qy qz qw")
    _check_finite(path, values, lines)
    return _poses_from_tq(path, values[:, 0:3], values[:, 3:7], lines)


def read_kitti(path) -> np.ndarray:
    """KITTI poses file -> T_wc (N, 4, 4)."""
    values, lines = read_table(path, columns=12, what="KITTI poses", layout=_KITTI_LAYOUT)
    _check_finite(path, values, lines)
    T = np.zeros((len(values), 4, 4))
    T[:, :3, :] = values.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    _check_rotations(path, T, lines)
    return T


def read_euroc_csv(path) -> Tuple[np.ndarray, np.ndarray]:
    """EuRoC ground-truth csv -> (timestamps (N,) s, T_wb (N, 4, 4)); extra columns are ignored.

    Timestamps are converted as float(ns) / 1e9, like evo.
    """
    values, lines = read_table(path, min_columns=8, what="EuRoC csv trajectory", layout=_EUROC_LAYOUT)
    values = values[:, :8]
    _check_finite(path, values, lines)
    t = values[:, 0] / 1e9
    _check_timestamps(path, t, lines)
    q_xyzw = values[:, [5, 6, 7, 4]]
    return t, _poses_from_tq(path, values[:, 1:4], q_xyzw, lines)


def detect_trajectory_format(path) -> str:
    """'euroc' for comma-separated rows, else 'tum' (8 fields) or 'kitti' (12 fields)."""
    number, line = first_data_line(path, "trajectory file")
    if not line:
        raise DatasetError(f"trajectory file {path} has no data rows")
    if "," in line:
        return "euroc"
    fields = line.split()
    if len(fields) == 8:
        return "tum"
    if len(fields) == 12:
        return "kitti"
    raise DatasetError(f"{path}:{number}: cannot tell the trajectory format from a row of {len(fields)} fields "
                       f"(expected 8 for TUM '{_TUM_LAYOUT}', 12 for KITTI, or a comma-separated EuRoC csv)")


def read_trajectory(path, format: str = "auto") -> Tuple[Optional[np.ndarray], np.ndarray]:
    """Any trajectory file -> (timestamps (N,) s or None for KITTI, T_wc (N, 4, 4)).

    format: 'auto' (from the first data row: commas -> euroc, 8 fields -> tum, 12 -> kitti),
    'tum', 'kitti' or 'euroc'.
    """
    fmt = detect_trajectory_format(path) if format == "auto" else format
    if fmt == "tum":
        return read_tum(path)
    if fmt == "kitti":
        return None, read_kitti(path)
    if fmt == "euroc":
        return read_euroc_csv(path)
    raise DatasetError(f"unknown trajectory format {format!r} for {path}: expected one of "
                       f"auto, {', '.join(TRAJECTORY_FORMATS)}")


# --------------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------------
def _poses_to_write(T, what: str) -> np.ndarray:
    """(N, 4, 4) valid poses; GeometryError naming `what` for a bad shape, NaN or non-rigid pose."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4):
        T = T[None]
    return check_pose(T, what, atol=ROTATION_TOL)


def _tum_lines(timestamps, T, what: str) -> list:
    T = _poses_to_write(T, what)
    t = np.atleast_1d(np.asarray(timestamps, dtype=np.float64))
    if t.shape != (len(T),) or not np.all(np.isfinite(t)):
        raise GeometryError(f"{what}: expected {len(T)} finite timestamps, got shape {t.shape}")
    xyz, q = pose_to_tq(T)
    rows = np.column_stack([xyz, q])
    return [f"{ti:.9f} " + " ".join(f"{v:.15g}" for v in row) + "\n" for ti, row in zip(t, rows)]


def _kitti_lines(T, what: str) -> list:
    T = _poses_to_write(T, what)
    return [" ".join(f"{v:.15g}" for v in row) + "\n" for row in T[:, :3, :].reshape(-1, 12)]


def write_tum(path, timestamps, T) -> None:
    """Write (N,) timestamps (s) and (N, 4, 4) T_wc as a TUM file (quaternion with qw >= 0)."""
    lines = _tum_lines(timestamps, T, f"write_tum({path})")
    Path(path).write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(lines))


def write_kitti(path, T) -> None:
    """Write (N, 4, 4) T_wc as a KITTI poses file (12 numbers per line)."""
    Path(path).write_text("".join(_kitti_lines(T, f"write_kitti({path})")))


class TrajectoryWriter:
    """Appends one pose per `write` call and flushes, so a crash keeps every line written.

    format: 'tum' (timestamp + translation + quaternion) or 'kitti' (timestamp ignored).
    Use as a context manager or call `close()`. The file is truncated when opened.
    """

    def __init__(self, path, format: str = "tum"):
        if format not in ("tum", "kitti"):
            raise DatasetError(f"TrajectoryWriter({path}): format {format!r} not supported, expected 'tum' or 'kitti'")
        self.path = Path(path)
        self.format = format
        self.count = 0
        self._file = open(self.path, "w")
        if format == "tum":
            self._file.write("# timestamp tx ty tz qx qy qz qw\n")
            self._file.flush()

    def write(self, timestamp: float, T_wc) -> None:
        """Append the pose `T_wc` (4, 4) at `timestamp` (s) and flush it to disk."""
        what = f"TrajectoryWriter({self.path}) pose {self.count}"
        lines = _tum_lines([timestamp], T_wc, what) if self.format == "tum" else _kitti_lines(T_wc, what)
        self._file.write(lines[0])
        self._file.flush()
        self.count += 1

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------------------------------
# Association
# --------------------------------------------------------------------------------------------------
def match_nearest(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float) -> Tuple[np.ndarray, np.ndarray]:
    """For each of stamps_1, the nearest of the sorted stamps_2 within max_diff (s).

    Returns (idx_1, idx_2) of the stamps_1 entries that found a partner. The same rule as evo's
    `matching_time_indices`, vectorised (on equal distance the earlier stamp of stamps_2 wins).
    """
    stamps_1 = np.asarray(stamps_1, dtype=np.float64)
    stamps_2 = np.asarray(stamps_2, dtype=np.float64)
    n2 = len(stamps_2)
    in_range = (stamps_1 >= stamps_2[0] - max_diff) & (stamps_1 <= stamps_2[-1] + max_diff)
    upper = np.minimum(np.searchsorted(stamps_2, stamps_1, side="right"), n2 - 1)
    diff_ub = stamps_2[upper] - stamps_1
    diff_lb = np.where(upper > 0, stamps_1 - stamps_2[np.maximum(upper - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = in_range & (take_ub | take_lb)
    best = np.where(take_ub, upper, upper - 1)
    return np.flatnonzero(keep), best[keep]


def associate(t_ref, t_est, max_diff: float = 0.01, offset: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Pair timestamps like evo's `sync.associate_trajectories` (nearest time within max_diff).

    The shorter list is matched into the longer one (so none of its entries can be paired twice),
    with `offset` (s) added to t_est. Returns (idx_ref, idx_est) int arrays in the order of the
    shorter list. Both lists must be non-decreasing (as the readers guarantee). Raises
    DatasetError when no pair is within max_diff.
    """
    t_ref = np.asarray(t_ref, dtype=np.float64).ravel()
    t_est = np.asarray(t_est, dtype=np.float64).ravel()
    for name, t in (("reference", t_ref), ("estimate", t_est)):
        if t.size == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
            raise DatasetError(f"associate: {name} timestamps must be a non-empty, finite, increasing list")
    est_longer = len(t_est) > len(t_ref)
    if est_longer:
        idx_ref, idx_est = match_nearest(t_ref, t_est + offset, max_diff)
    else:
        idx_est, idx_ref = match_nearest(t_est, t_ref - offset, max_diff)
    if idx_ref.size == 0:
        raise DatasetError(
            f"no timestamps associate within max_diff={max_diff} s (offset {offset} s): reference spans "
            f"[{t_ref[0]:.6f}, {t_ref[-1]:.6f}] s, estimate [{t_est[0]:.6f}, {t_est[-1]:.6f}] s")
    return idx_ref, idx_est


def groundtruth_at(t_frames, t_gt, T_gt, max_diff: float, source) -> np.ndarray:
    """Ground truth for each frame: the pose of the nearest ground-truth stamp within max_diff (s).

    Returns (N, 4, 4) with NaN for frames that have none. Raises DatasetError naming `source`
    (the ground-truth file) when no frame has a ground-truth stamp within max_diff.
    """
    t_frames = np.asarray(t_frames, dtype=np.float64)
    out = np.full((len(t_frames), 4, 4), np.nan)
    idx_frame, idx_gt = match_nearest(t_frames, t_gt, max_diff)
    if idx_frame.size == 0:
        raise DatasetError(
            f"ground truth {source} does not associate with any frame within {max_diff} s: frames span "
            f"[{t_frames[0]:.6f}, {t_frames[-1]:.6f}] s, ground truth [{t_gt[0]:.6f}, {t_gt[-1]:.6f}] s")
    out[idx_frame] = T_gt[idx_gt]
    return out
