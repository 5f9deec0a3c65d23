"""Tracking a frame: search centres from the constant-velocity prediction, the tracker call (against
the reference image the caller chooses), and pose-only optimisation with each observation's
information matrix.

Poses are ``T_cw`` (world -> camera). The velocity is the last relative motion
``V = T_cw[k-1] T_cw[k-2]^-1``, so the prediction is ``T_cw[k] = V T_cw[k-1]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from momentba_plugin.ba.pose_only import solve_pose
from momentba_plugin.errors import SolverError
from momentba_plugin.vo import triangulation as tri
from momentba_plugin.vo.measurements import calibrated_covariance, to_undistorted


@dataclass
class TrackedFrame:
    """Tracker output for the live tracks, already in BA terms. ``ok`` (N,): tracked, inside the
    image, usable covariance; positions/covariances are valid where ok."""

    uv_d: np.ndarray
    uv: np.ndarray
    cov: np.ndarray
    info: np.ndarray
    ok: np.ndarray


def search_centres(camera, T_pred, T_last, uv_d, uv, xyz, has_point, median_depth: float) -> np.ndarray:
    """Predicted distorted pixels (N, 2) of the live tracks in the new frame.

    Tracks with a map point: the point `xyz` projected with the predicted pose. Candidates: their
    last undistorted position back-projected at the median scene depth from the last pose and
    projected with the predicted pose. Predictions behind the camera fall back to the last position.
    """
    n = len(uv_d)
    if n == 0:
        return np.zeros((0, 2))
    fx, fy, cx, cy = camera.params
    X = np.array(xyz, dtype=np.float64)
    cand = ~has_point
    if cand.any():
        rays = np.column_stack([(uv[cand, 0] - cx) / fx, (uv[cand, 1] - cy) / fy, np.ones(cand.sum())])
        X_last = rays * median_depth
        R, t = T_last[:3, :3], T_last[:3, 3]
        X[cand] = (X_last - t) @ R  # camera -> world
    Xc = tri.camera_points(T_pred, X)
    pred, valid = camera.project(Xc)
    return np.where(valid[:, None] & np.isfinite(pred), pred, uv_d)


def track_into(tracker, ref_image, cur_image, uv_d, predicted, camera, border: float,
               calibration: tuple | None = None) -> TrackedFrame:
    """Run the tracker on the live tracks and convert its output to undistorted measurements;
    `calibration`: (magnitude_exponent, anisotropy_exponent, reference_px2) of
    `calibrated_covariance`, applied in the tracker's image (None: covariances as given)."""
    n = len(uv_d)
    if n == 0:
        empty = np.zeros((0, 2))
        return TrackedFrame(empty, empty, np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), np.zeros(0, bool))
    res = tracker.track(ref_image, cur_image, uv_d, predicted=predicted)
    kps = np.asarray(res.kps, np.float64)
    ok = np.asarray(res.valid, bool) & np.isfinite(kps).all(axis=1)
    kps = np.where(ok[:, None], kps, 0.0)
    ok &= camera.in_image(kps, border)
    cov_d = np.where(ok[:, None, None], res.cov, np.eye(2))
    if calibration is not None:
        cov_d = calibrated_covariance(cov_d, *calibration)
    uv, cov, info, good = to_undistorted(camera, kps, cov_d)
    return TrackedFrame(kps, uv, cov, info, ok & good)


def optimise_pose(T_init, xyz, uv, info, K, *, huber: float, rounds: int, iterations: int):
    """(T_cw (4, 4), inliers (N,)) from pose-only optimisation (ORB-SLAM's PoseOptimization), or
    (T_init, all False) when too few observations remain."""
    if len(uv) < 3:
        return T_init, np.zeros(len(uv), bool)
    try:
        res = solve_pose(T_init, xyz, uv, info, K, huber=huber, rounds=rounds, iters_per_round=iterations,
                         invalid_info="reject")
    except SolverError:
        return T_init, np.zeros(len(uv), bool)
    return res.T_cw, np.asarray(res.inliers, bool)
