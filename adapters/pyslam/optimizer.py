"""Drop-in replacements for pyslam's ``optimizer_g2o.local_bundle_adjustment`` and
``optimizer_g2o.pose_optimization`` that run MomentBA's solvers with per-keypoint information.

Read against luigifreda/pyslam at commit e7a0628acc71469a950096fa267d9bf76d22a04f
(``pyslam/slam/optimizer_g2o.py``). Same signatures, return values and side effects; what
changes is the weight of each monocular edge: pyslam uses ``inv_level_sigmas2[octave] * I``,
here ``kf.kps_info[idx]`` (2x2, px^-2, in the undistorted pixels ``kpsu``; see `attach`) and the
octave term only where a keypoint has no information of its own.

Frames: ``kf.Tcw()`` is world -> camera (4x4); ``p.pt()`` world point (metres); ``kf.kpsu[idx]``
undistorted pixel (u = column, v = row). chi^2 of an edge is ``r^T W r`` (pyslam's ``edge.chi2()``)
and 5.991 is the 2-dof 95% threshold, for the Huber kernel and for outliers alike.

Schedules (pyslam's, reproduced with `solve_ba` / `solve_pose` instead of g2o):

local_bundle_adjustment: keyframes with ``kid == 0`` or in ``keyframes_ref`` are fixed; 5 LM
iterations with Huber; observations with chi^2 > 5.991 or behind the camera leave the problem;
``rounds`` more iterations without the kernel; every observation is then re-checked at the
solution and the failing ones are removed from the map with ``p.remove_observation(kf, idx,
map_no_lock=True)``; under ``map_lock``: ``kf.update_pose(T)``, ``kf.lba_count += 1`` and (unless
``fixed_points``) ``p.update_position(X)``, ``p.update_normal_and_depth(force=True)``. Returns
(mean chi^2 of the active edges, ratio of bad observations); (-1, 0) if aborted before starting.

pose_optimization: 4 rounds of ``rounds`` LM iterations, each from the input pose on the current
inliers, Huber on the first three; after each round all edges are re-classified
(``frame.outliers[idx]``); a point behind the camera also counts as an outlier (g2o's pinhole edge
would score its mirrored projection). Fewer than 3 edges: (0, False, 0). is_ok is False with fewer than 10
inliers, or with more than 15 inliers and an outlier ratio above
``Parameters.kMaxOutliersRatioInPoseOptimization``; the pose is written (``frame.update_pose``)
only when is_ok. Returns (mean chi^2, is_ok, number of inliers).

Stereo observations (``kps_ur[idx] >= 0``) are not supported: the adapters are monocular.
"""
from __future__ import annotations

import logging
from collections import Counter
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np

from momentba_plugin.ba import solve_ba, solve_pose
from momentba_plugin.ba.problem import MIN_DEPTH
from momentba_plugin.errors import ConfigError, SolverError

log = logging.getLogger(__name__)

CHI2_MONO = 5.991  #: chi^2, 2 dof, 95%: Huber threshold and outlier test (pyslam's chi2Mono)
LBA_ROBUST_ITERS = 5  #: pyslam's ``opt.optimize(5)`` before the first outlier check
POSE_ROUNDS = 4  #: pyslam's pose-optimisation outer rounds
POSE_ROBUST_ROUNDS = 3  #: rounds with the Huber kernel (pyslam drops it after round index 2)
MIN_POSE_EDGES = 3  #: fewer edges: pose_optimization returns (0, False, 0)
MIN_POSE_EDGES_TO_CONTINUE = 10  #: fewer edges in the graph: stop after the first round
MIN_POSE_INLIERS = 10  #: fewer inliers: is_ok = False
MIN_POSE_INLIERS_FOR_RATIO = 15  #: the outlier-ratio test applies above this many inliers


@dataclass
class PyslamContext:
    """What the replacements read from pyslam at call time.

    feature_shared: pyslam's ``FeatureTrackerShared`` class (its ``feature_manager.inv_level_sigmas2``
    is the fallback information per octave, px^-2). max_outliers_ratio: pyslam's
    ``Parameters.kMaxOutliersRatioInPoseOptimization``.
    """

    feature_shared: object
    max_outliers_ratio: float = 0.9


_context: PyslamContext | None = None
#: how often each replacement ran since `configure` (what a run report shows to prove the patch took effect)
CALLS: Counter = Counter()


def configure(feature_shared, max_outliers_ratio: float = 0.9) -> None:
    """Point the replacements at pyslam's shared feature state (done by `install`)."""
    global _context
    _context = PyslamContext(feature_shared, float(max_outliers_ratio))
    CALLS.clear()


def reset() -> None:
    """Forget the pyslam context (done by `uninstall`)."""
    global _context
    _context = None


def _inv_level_sigmas2() -> np.ndarray:
    if _context is None:
        raise ConfigError("adapters.pyslam.optimizer: not configured; call adapters.pyslam.install() "
                          "(or optimizer.configure(FeatureTrackerShared)) before optimising")
    manager = getattr(_context.feature_shared, "feature_manager", None)
    sig = getattr(manager, "inv_level_sigmas2", None)
    if sig is None:
        raise ConfigError("FeatureTrackerShared.feature_manager.inv_level_sigmas2: not set; pyslam sets it in "
                          "FeatureTrackerShared.set_feature_tracker(tracker) before tracking starts")
    return np.asarray(sig, dtype=np.float64)


def observation_information(frame, idxs) -> np.ndarray:
    """Information (n, 2, 2) px^-2 of the keypoints ``idxs`` of a pyslam Frame/KeyFrame.

    ``frame.kps_info[idxs]`` where the frame carries it (rows with NaN count as missing), else
    ``inv_level_sigmas2[frame.octaves[idxs]] * I`` (pyslam's own weighting).
    """
    idxs = np.asarray(idxs, dtype=np.int64)
    level = _inv_level_sigmas2()
    octaves = np.asarray(frame.octaves)[idxs].astype(np.int64)
    if octaves.size and octaves.max() >= len(level):
        raise ConfigError(f"frame {getattr(frame, 'id', '?')}: octave {int(octaves.max())} outside "
                          f"inv_level_sigmas2 (length {len(level)})")
    info = level[octaves][:, None, None] * np.eye(2)
    own = getattr(frame, "kps_info", None)
    if own is not None:
        mine = np.asarray(own, dtype=np.float64)[idxs]
        has = np.isfinite(mine).all(axis=(1, 2))
        info[has] = mine[has]
    return info


def _check_mono(frame, idxs) -> None:
    ur = getattr(frame, "kps_ur", None)
    if ur is not None and len(idxs) and (np.asarray(ur)[np.asarray(idxs)] >= 0).any():
        raise ConfigError(f"frame {getattr(frame, 'id', '?')}: stereo observations (kps_ur >= 0) are not "
                          "supported by the MomentBA adapters; run pyslam with sensor_type: mono")


def _intrinsics(frames) -> tuple:
    Ks = {(float(f.camera.fx), float(f.camera.fy), float(f.camera.cx), float(f.camera.cy)) for f in frames}
    if len(Ks) != 1:
        raise ConfigError(f"local_bundle_adjustment: keyframes use {len(Ks)} different cameras (fx, fy, cx, cy); "
                          "the MomentBA adapter expects a single monocular camera")
    return Ks.pop()


def _chi2_and_depth(T_cw, X, cam, pt, uv, info, K):
    """Per-observation chi^2 = r^T W r (px^2 weighted) and camera-frame depth (metres)."""
    fx, fy, cx, cy = K
    Xc = np.einsum("oij,oj->oi", T_cw[cam, :3, :3], X[pt]) + T_cw[cam, :3, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = np.stack([fx * Xc[:, 0] / z + cx, fy * Xc[:, 1] / z + cy], axis=1)
    r = uv - proj
    chi2 = np.einsum("oi,oij,oj->o", r, info, r)
    return np.where(z > MIN_DEPTH, chi2, np.inf), z


def _is_set(flag) -> bool:
    return flag is not None and bool(flag.value)


@dataclass
class _LocalProblem:
    """The local BA as arrays: poses (M, 4, 4) T_cw, points (P, 3) world, observations (O,)."""

    keyframes: list
    points: list
    T_cw: np.ndarray
    X: np.ndarray
    cam: np.ndarray
    pt: np.ndarray
    kp_idx: np.ndarray
    uv: np.ndarray
    info: np.ndarray
    fixed: np.ndarray
    K: tuple


def _gather_local(keyframes, points, keyframes_ref) -> _LocalProblem:
    kfs = []
    for kf in list(keyframes) + list(keyframes_ref):
        if not kf.is_bad() and kf not in kfs:
            kfs.append(kf)
    refs = set(keyframes_ref)
    kf_index = {kf: i for i, kf in enumerate(kfs)}
    good_points = [p for p in points if p is not None and not p.is_bad()]
    rows = []
    for pi, p in enumerate(good_points):  # reading pyslam's object graph: one pass over observations
        for kf, idx in p.observations():
            k = kf_index.get(kf)
            if k is None or kf.is_bad():
                continue
            if kf.get_point_match(idx) is not p:
                raise SolverError(f"keyframe {kf.id}: keypoint {idx} is not matched to map point {p.id}, "
                                  "although the point lists that observation (inconsistent map)")
            rows.append((pi, k, idx))
    obs = np.asarray(rows, dtype=np.int64).reshape(-1, 3)
    pt, cam, kp_idx = obs[:, 0], obs[:, 1], obs[:, 2]
    uv = np.zeros((len(obs), 2))
    info = np.zeros((len(obs), 2, 2))
    for k, kf in enumerate(kfs):
        sel = np.flatnonzero(cam == k)
        _check_mono(kf, kp_idx[sel])
        uv[sel] = np.asarray(kf.kpsu, dtype=np.float64)[kp_idx[sel]]
        info[sel] = observation_information(kf, kp_idx[sel])
    T = np.array([kf.Tcw() for kf in kfs], dtype=np.float64).reshape(-1, 4, 4)
    X = np.array([np.asarray(p.pt(), dtype=np.float64)[:3] for p in good_points]).reshape(-1, 3)
    fixed = np.array([kf.kid == 0 or kf in refs for kf in kfs], dtype=bool)
    return _LocalProblem(kfs, good_points, T, X, cam, pt, kp_idx, uv, info, fixed,
                         _intrinsics(kfs) if kfs else (1.0, 1.0, 0.0, 0.0))


def _solve_active(prob: _LocalProblem, T, X, active, *, huber, iters, fixed_points):
    """Run `solve_ba` on the active observations (points without any keep their estimate)."""
    sel = np.flatnonzero(active)
    if sel.size == 0:
        return T, X
    used = np.unique(prob.pt[sel])
    remap = np.full(len(X), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    res = solve_ba(T, X[used], prob.cam[sel], remap[prob.pt[sel]], prob.uv[sel], prob.info[sel], prob.K,
                   fixed=np.flatnonzero(prob.fixed), fixed_points=np.ones(len(used), bool) if fixed_points else None,
                   huber=huber, max_iters=iters, invalid_info="reject")
    X = X.copy()
    X[used] = res.points
    return res.T_cw, X


def local_bundle_adjustment(keyframes, points, keyframes_ref=None, fixed_points=False, verbose=False, rounds=10,
                            abort_flag=None, mp_abort_flag=None, map_lock=None):
    """pyslam's local BA with per-keypoint information; see the module docstring.

    Returns (mean_squared_error, ratio_bad_observations).
    """
    CALLS["local_bundle_adjustment"] += 1
    keyframes_ref = [] if keyframes_ref is None else keyframes_ref
    prob = _gather_local(keyframes, points, keyframes_ref)
    if _is_set(abort_flag) or _is_set(mp_abort_flag):
        return -1, 0
    num_edges = len(prob.cam)
    log.log(logging.INFO if verbose else logging.DEBUG,
            "local_bundle_adjustment: %d keyframes (%d fixed), %d points, %d edges",
            len(prob.keyframes), int(prob.fixed.sum()), len(prob.points), num_edges)
    T, X = prob.T_cw, prob.X
    active = np.ones(num_edges, dtype=bool)
    T, X = _solve_active(prob, T, X, active, huber=CHI2_MONO, iters=LBA_ROBUST_ITERS, fixed_points=fixed_points)
    if not (_is_set(abort_flag) or _is_set(mp_abort_flag)):
        chi2, _ = _chi2_and_depth(T, X, prob.cam, prob.pt, prob.uv, prob.info, prob.K)
        active = chi2 <= CHI2_MONO
        T, X = _solve_active(prob, T, X, active, huber=None, iters=int(rounds), fixed_points=fixed_points)
    chi2, _ = _chi2_and_depth(T, X, prob.cam, prob.pt, prob.uv, prob.info, prob.K)
    bad = ~(chi2 <= CHI2_MONO)
    with (map_lock if map_lock is not None else nullcontext()):
        for o in np.flatnonzero(bad):
            p, kf, idx = prob.points[prob.pt[o]], prob.keyframes[prob.cam[o]], int(prob.kp_idx[o])
            if kf.get_point_match(idx) is not None:
                p.remove_observation(kf, idx, map_no_lock=True)
        for k, kf in enumerate(prob.keyframes):
            kf.update_pose(T[k])
            kf.lba_count += 1
        if not fixed_points:
            for j, p in enumerate(prob.points):
                p.update_position(X[j].copy())
                p.update_normal_and_depth(force=True)
    num_active = int(active.sum())
    mse = float(chi2[active].sum()) / max(num_active, 1)
    return mse, int(bad.sum()) / max(num_edges, 1)


def local_bundle_adjustment_parallel(keyframes, points, keyframes_ref=None, fixed_points=False, verbose=False,
                                     rounds=10, abort_flag=None, mp_abort_flag=None, map_lock=None):
    """Stand-in for pyslam's process-parallel LBA (``Parameters.kUseParallelProcessLBA``): the same
    MomentBA local BA, run in the calling process (numpy releases the GIL in its BLAS work)."""
    return local_bundle_adjustment(keyframes, points, keyframes_ref, fixed_points, verbose, rounds,
                                   abort_flag=abort_flag, mp_abort_flag=mp_abort_flag, map_lock=map_lock)


def pose_optimization(frame, verbose=False, rounds=10):
    """pyslam's pose-only optimisation with per-keypoint information; see the module docstring.

    Returns (mean_squared_error, is_ok, num_valid_points).
    """
    CALLS["pose_optimization"] += 1
    points = frame.points
    idxs = np.array([i for i, p in enumerate(points) if p is not None], dtype=np.int64)
    lock = getattr(points[idxs[0]], "global_lock", None) if idxs.size else None
    with (lock if lock is not None else nullcontext()):
        Xw = np.array([np.asarray(points[i].pt(), dtype=np.float64)[:3] for i in idxs]).reshape(-1, 3)
        frame.outliers[idxs] = False
    _check_mono(frame, idxs)
    num_edges = len(idxs)
    if num_edges < MIN_POSE_EDGES:
        log.warning("pose_optimization: not enough correspondences (%d)", num_edges)
        return 0, False, 0
    uv = np.asarray(frame.kpsu, dtype=np.float64)[idxs]
    info = observation_information(frame, idxs)
    c = frame.camera
    K = (float(c.fx), float(c.fy), float(c.cx), float(c.cy))
    T0 = np.asarray(frame.Tcw(), dtype=np.float64)
    zeros = np.zeros(num_edges, dtype=np.int64)
    T, inlier = T0, np.ones(num_edges, dtype=bool)
    for it in range(POSE_ROUNDS):
        active = inlier
        T = T0
        if active.sum() >= MIN_POSE_EDGES:
            huber = CHI2_MONO if it < POSE_ROBUST_ROUNDS else None
            T = solve_pose(T0, Xw[active], uv[active], info[active], K, huber=huber, rounds=1,
                           iters_per_round=int(rounds), invalid_info="reject").T_cw
        chi2, _ = _chi2_and_depth(T[None], Xw, zeros, np.arange(num_edges), uv, info, K)
        inlier = chi2 <= CHI2_MONO
        frame.outliers[idxs] = ~inlier
        if num_edges < MIN_POSE_EDGES_TO_CONTINUE:
            log.warning("pose_optimization: stopped - not enough edges (%d)", num_edges)
            break
    num_bad = int((~inlier).sum())
    num_valid = num_edges - num_bad
    is_ok = num_valid >= MIN_POSE_INLIERS
    ratio_bad = num_bad / max(num_edges, 1)
    if num_valid > MIN_POSE_INLIERS_FOR_RATIO and _context is not None and ratio_bad > _context.max_outliers_ratio:
        is_ok = False
    log.log(logging.INFO if verbose else logging.DEBUG, "pose_optimization: %d points, %d bad, ok %s",
            num_edges, num_bad, is_ok)
    if is_ok:
        frame.update_pose(T)
    mse = float(chi2[active].sum()) / max(num_valid, 1)
    return mse, is_ok, num_valid
