"""Trajectory metrics: Umeyama alignment (SE(3) / Sim(3)), relative pose error (RPE), absolute
trajectory error (ATE) and the KITTI odometry segment metric.

All inputs are already-associated pose arrays ``(N, 4, 4)`` float64 of ``T_wc`` (camera -> world,
what trajectory files store); row ``k`` of ``gt`` and ``est`` describe the same instant. Use
`momentba_plugin.io.trajectory.associate` to pair timestamped files first.

The numbers equal evo's (``evo_rpe ... -d DELTA -u f -a -s -r trans_part | angle_deg | angle_rad``,
``evo_ape ... -a -s``), to rounding:

* Alignment is Umeyama's least-squares fit of the estimated positions to the ground-truth
  positions. With Sim(3) every estimated translation is scaled by ``s`` first, then the rigid
  ``(R, t)`` is applied on the left: ``T' = [[R R_k, s R t_k + t], [0, 1]]``.
* RPE pairs are consecutive, non-overlapping index pairs ``(0, d), (d, 2d), ...`` (evo's
  ``all_pairs=False``), and the error of a pair is
  ``E_ij = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j)``; ``t_rel = |trans(E_ij)|`` (metres per delta in
  the ground-truth unit), ``r_rel`` = rotation angle of ``E_ij``. Inverses use the transpose of the
  rotation block, as evo does.
* The rotation angle is taken of the nearest rotation matrix (SVD polar factor) of the rotation
  block, which is what scipy's ``Rotation.from_matrix`` (used by evo) does for matrices that are
  not exactly orthonormal (trajectory files with few digits); then ``atan2(|skew|, (tr - 1)/2)``,
  accurate near 0 and pi.
* Statistics: rmse, mean, median, std (population, ddof = 0), max, min.
"""
from __future__ import annotations

from typing import Dict, Sequence, Tuple

import numpy as np

from momentba_plugin.errors import ConfigError, DatasetError, GeometryError
from momentba_plugin.geometry.lie import is_valid_pose, rotation_angle, se3_inverse

#: accepted values of the ``align`` argument (evo: none, ``-a``, ``-a -s``)
ALIGN_MODES = ("sim3", "se3", "none")

#: names and order of the summary statistics of an error vector
STAT_KEYS = ("rmse", "mean", "median", "std", "max", "min")

#: KITTI odometry devkit segment lengths, metres
KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)

#: tolerance on |R^T R - I|, |det R - 1| and the last row when checking input poses; loose enough
#: for files written with float32 or 6-7 significant digits, tight enough to reject scaled or
#: corrupted matrices
POSE_TOLERANCE = 1e-4


# --------------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------------
def _check_poses(T, name: str) -> np.ndarray:
    """``T`` as an (N, 4, 4) float64 array of rigid transforms; DatasetError naming ``name`` otherwise."""
    a = np.asarray(T)
    if a.ndim != 3 or a.shape[1:] != (4, 4) or not np.issubdtype(a.dtype, np.number):
        raise DatasetError(f"{name}: expected poses of shape (N, 4, 4), got shape {a.shape} dtype {a.dtype}")
    a = a.astype(np.float64)
    if len(a) == 0:
        raise DatasetError(f"{name}: trajectory is empty")
    finite = np.all(np.isfinite(a), axis=(1, 2))
    if not np.all(finite):
        bad = np.flatnonzero(~finite)
        raise DatasetError(f"{name}: {len(bad)} pose(s) contain NaN or inf (first at index {bad[0]})")
    valid = is_valid_pose(a, atol=POSE_TOLERANCE)
    if not np.all(valid):
        bad = np.flatnonzero(~valid)
        raise DatasetError(
            f"{name}: {len(bad)} pose(s) are not rigid transforms (first at index {bad[0]}): expected an "
            f"orthonormal rotation with det +1 and last row (0, 0, 0, 1) within {POSE_TOLERANCE}")
    return a


def _check_pair(gt, est) -> Tuple[np.ndarray, np.ndarray]:
    """Validate both trajectories and that they have one pose per common instant."""
    gt = _check_poses(gt, "ground truth")
    est = _check_poses(est, "estimate")
    if len(gt) != len(est):
        raise DatasetError(
            f"ground truth has {len(gt)} poses but estimate has {len(est)}: associate them first "
            f"(momentba_plugin.io.trajectory.associate) so that row k of both is the same instant")
    return gt, est


def _whole_number(value, name: str) -> int:
    """``value`` as an int >= 1 (a number of frames); ConfigError naming ``name`` otherwise."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1:
        return int(value)
    if isinstance(value, (float, np.floating)) and float(value).is_integer() and value >= 1:
        return int(value)
    raise ConfigError(f"{name}: expected a whole number of frames >= 1, got {value!r}")


def _check_align(align: str) -> str:
    if align not in ALIGN_MODES:
        raise ConfigError(f"align: expected one of {', '.join(ALIGN_MODES)}, got {align!r}")
    return align


# --------------------------------------------------------------------------------------------------
# Alignment
# --------------------------------------------------------------------------------------------------
def umeyama_alignment(src, dst, with_scale: bool) -> Tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` minimising ``sum_k |dst_k - (s R src_k + t)|²`` (Umeyama 1991).

    ``src``, ``dst``: (N, 3) corresponding points. ``s`` is 1.0 unless ``with_scale``. Raises
    GeometryError when the shapes differ or the points are degenerate (cross-covariance of rank
    < 2, e.g. all points equal or on one line), where the rotation is not unique.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise GeometryError(f"umeyama_alignment: expected two (N, 3) point arrays, got {src.shape} and {dst.shape}")
    mean_src, mean_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mean_src, dst - mean_dst
    var_src = np.sum(src_c ** 2) / len(src)
    cov = dst_c.T @ src_c / len(src)
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(np.float64).eps) < 2:
        raise GeometryError(
            f"umeyama_alignment: degenerate point sets (cross-covariance singular values {d}): "
            "need at least 3 non-collinear points")
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2] = -1.0  # reflection -> proper rotation
    R = (U * S) @ Vt
    s = float(np.dot(d, S) / var_src) if with_scale else 1.0
    t = mean_dst - s * (R @ mean_src)
    return R, t, s


def align_trajectory(gt, est, align: str = "sim3") -> Tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Align ``est`` to ``gt`` on positions: returns ``(est_aligned (N,4,4), R, t, s)``.

    ``align``: ``"sim3"`` (rotation, translation and scale; evo ``-a -s``), ``"se3"`` (rigid;
    evo ``-a``) or ``"none"`` (identity, s = 1). With Sim(3) the translation of every estimated
    pose is scaled by ``s``; rotations are only rotated.
    """
    gt, est = _check_pair(gt, est)
    _check_align(align)
    if align == "none":
        return est.copy(), np.eye(3), np.zeros(3), 1.0
    try:
        R, t, s = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=(align == "sim3"))
    except GeometryError as exc:
        raise DatasetError(f"cannot {align}-align the estimate to the ground truth: {exc}") from exc
    aligned = np.empty_like(est)
    aligned[:, :3, :3] = R @ est[:, :3, :3]
    aligned[:, :3, 3] = s * est[:, :3, 3] @ R.T + t
    aligned[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return aligned, R, t, s


# --------------------------------------------------------------------------------------------------
# Error statistics
# --------------------------------------------------------------------------------------------------
def error_statistics(errors) -> Dict[str, float]:
    """``{rmse, mean, median, std, max, min}`` of a non-empty 1-D error vector (std with ddof = 0)."""
    e = np.asarray(errors, dtype=np.float64)
    return {
        "rmse": float(np.sqrt(np.mean(e ** 2))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "max": float(np.max(e)),
        "min": float(np.min(e)),
    }


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius norm) to each (..., 3, 3) matrix: the SVD polar factor U Vᵀ."""
    U, _, Vt = np.linalg.svd(M)
    return U @ Vt


def _relative_motion_error(A_i, A_j, B_i, B_j) -> np.ndarray:
    """``(A_i^-1 A_j)^-1 (B_i^-1 B_j)`` for batches of (M, 4, 4) poses: how the motion of
    trajectory B between two instants differs from that of trajectory A."""
    return se3_inverse(se3_inverse(A_i) @ A_j) @ (se3_inverse(B_i) @ B_j)


# --------------------------------------------------------------------------------------------------
# RPE and ATE
# --------------------------------------------------------------------------------------------------
def rpe(gt, est, delta: int = 1, align: str = "sim3") -> dict:
    """Relative pose error over consecutive pairs ``(0, d), (d, 2d), ...`` with ``d = delta`` frames.

    ``gt``, ``est``: associated (N, 4, 4) ``T_wc``. ``est`` is aligned first (see
    `align_trajectory`; with SE(3) or no alignment the RPE is the same, with Sim(3) the estimated
    translations are scaled). Returns ``{"t_rel": stats (metres per delta, ground-truth units),
    "r_rel": stats (degrees), "r_rel_rad": stats (radians), "pairs": int, "scale": float}``
    where stats holds `STAT_KEYS`; equals ``evo_rpe -d delta -u f`` with ``-r trans_part``,
    ``angle_deg``, ``angle_rad``.
    """
    pairs = rpe_pairs(gt, est, delta, align)
    t_err, r_err = pairs["t_err"], pairs["r_err"]
    return {
        "t_rel": error_statistics(t_err),
        "r_rel": error_statistics(np.rad2deg(r_err)),
        "r_rel_rad": error_statistics(r_err),
        "pairs": int(len(t_err)),
        "scale": pairs["scale"],
    }


def rpe_pairs(gt, est, delta: int = 1, align: str = "sim3") -> dict:
    """The per-pair errors behind `rpe`: ``{"i", "j"}`` (P,) row indices of the pairs ``(0, d),
    (d, 2d), ...``, ``"t_err"`` (P,) metres per delta (ground-truth units), ``"r_err"`` (P,)
    radians, ``"scale"`` of the alignment."""
    delta = _whole_number(delta, "delta")
    gt, est = _check_pair(gt, est)
    if len(gt) < delta + 1:
        raise DatasetError(f"RPE with delta = {delta} frames needs at least {delta + 1} poses, got {len(gt)}")
    est_aligned, _, _, scale = align_trajectory(gt, est, align)
    ids = np.arange(0, len(gt), delta)
    i, j = ids[:-1], ids[1:]
    E = _relative_motion_error(gt[i], gt[j], est_aligned[i], est_aligned[j])
    return {"i": i, "j": j, "t_err": np.linalg.norm(E[:, :3, 3], axis=1),
            "r_err": rotation_angle(_nearest_rotation(E[:, :3, :3])), "scale": float(scale)}


def ate(gt, est, align: str = "sim3") -> dict:
    """Absolute trajectory error of the positions after alignment (evo_ape ``-r trans_part``).

    Returns `STAT_KEYS` (metres, ground-truth units) plus ``"scale"`` (1.0 unless Sim(3)) and
    ``"poses"`` (N).
    """
    gt, est = _check_pair(gt, est)
    est_aligned, _, _, scale = align_trajectory(gt, est, align)
    stats = error_statistics(np.linalg.norm(est_aligned[:, :3, 3] - gt[:, :3, 3], axis=1))
    stats.update(scale=float(scale), poses=int(len(gt)))
    return stats


# --------------------------------------------------------------------------------------------------
# KITTI segment metric
# --------------------------------------------------------------------------------------------------
def _segment_summary(t_err: np.ndarray, r_err: np.ndarray) -> dict:
    """Mean t_err (fraction) and r_err (rad/m) as % and deg/100 m; nan with segments 0 when empty."""
    if len(t_err) == 0:
        return {"t_err_percent": float("nan"), "r_err_deg_per_100m": float("nan"), "segments": 0}
    return {
        "t_err_percent": float(100.0 * np.mean(t_err)),
        "r_err_deg_per_100m": float(100.0 * np.rad2deg(np.mean(r_err))),
        "segments": int(len(t_err)),
    }


def kitti_segment_metric(gt, est, lengths: Sequence[float] = KITTI_LENGTHS, step: int = 10) -> dict:
    """KITTI odometry devkit error (evaluate_odometry.cpp) of ``est`` against ``gt``, no alignment.

    Segments start every ``step`` frames (10 = one second at 10 Hz). For a start frame ``f`` and
    length ``L`` the end frame is the first ``l`` whose ground-truth path distance from the start
    exceeds ``L`` (strictly); segments running past the end are dropped. Per segment,
    ``E = (est_f^-1 est_l)^-1 (gt_f^-1 gt_l)``, ``t_err = |trans(E)| / L``,
    ``r_err = angle(E) / L``. Returns
    ``{"t_err_percent", "r_err_deg_per_100m", "segments", "per_length": {L: {same keys}}}``:
    means over all segments of all lengths (as the devkit's overall number) and per length.
    When no segment of some (or any) length fits the trajectory, that entry holds nan with
    ``segments`` 0. Distances are accumulated in float64 (the devkit uses float32).
    """
    gt, est = _check_pair(gt, est)
    lengths = np.asarray(lengths, dtype=np.float64).reshape(-1)
    if len(lengths) == 0 or not np.all(np.isfinite(lengths) & (lengths > 0)):
        raise ConfigError(f"lengths: expected positive segment lengths in metres, got {lengths.tolist()}")
    step = _whole_number(step, "step")
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    first = np.arange(0, len(gt), step)
    # last[a, b]: end frame of the segment of length b starting at first[a] (len(gt) = does not fit)
    last = np.searchsorted(dist, dist[first, None] + lengths[None, :], side="right")
    fits = last < len(gt)
    f_idx, len_idx = np.nonzero(fits)
    f, l, L = first[f_idx], last[f_idx, len_idx], lengths[len_idx]
    E = _relative_motion_error(est[f], est[l], gt[f], gt[l])
    t_err = np.linalg.norm(E[:, :3, 3], axis=1) / L
    r_err = rotation_angle(_nearest_rotation(E[:, :3, :3])) / L
    result = _segment_summary(t_err, r_err)
    result["per_length"] = {float(length): _segment_summary(t_err[len_idx == b], r_err[len_idx == b])
                            for b, length in enumerate(lengths)}
    return result
