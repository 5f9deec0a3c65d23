"""Local mapping at each new keyframe: the keyframe decision (with its reference count), new map
points from candidate tracks, local bundle adjustment over a covisibility window, outlier removal,
and the culling of redundant keyframes (ORB-SLAM's KeyFrameCulling; off by default).

A candidate track (no map point yet) is triangulated between its oldest observation in the map
and the new keyframe once the ray angle reaches the threshold; until then it keeps being tracked.
Local BA: the new keyframe and its ``window - 1`` most covisible keyframes are free; the other
keyframes (still in the map) that see the window's points are fixed. The monocular gauge (pose +
scale, 7 dof) needs at least ``min_fixed_keyframes`` (default 2) fixed poses: when the covisible
neighbours outside the window are fewer, the oldest keyframes of the window are fixed as well.
The BA is prepared (`prepare_local_ba`: a copy of the window), solved (`mapping_worker.run_solver`,
here or in a worker) and applied by keyframe and point id (`apply_local_ba`), so the map may change
between the first and the last step (`mapping.pipelined_ba`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from momentba_plugin.vo import triangulation as tri
from momentba_plugin.vo.config import MappingConfig
from momentba_plugin.vo.map import Keyframe, Map
from momentba_plugin.vo.mapping_worker import run_solver
from momentba_plugin.vo.measurements import floored_information
from momentba_plugin.vo.poses import orthonormalised


def need_keyframe(cfg: MappingConfig, frames_since: int, n_mapped: int, n_mapped_ref: int, n_tracks: int,
                  baseline_ratio: float, mapping_busy: bool = False) -> bool:
    """ORB-SLAM-like decision (docs/vo.md "Keyframes"). `n_mapped`: live tracks with a map point;
    `n_mapped_ref`: the reference's count (`reference_count`); `baseline_ratio`: camera displacement
    since the last keyframe over the median depth. None before ``keyframe_min_frames``; an urgent one
    (max frames reached, fewer than ``keyframe_min_tracks`` live tracks, or tracked points below
    ``keyframe_weak_ratio`` x the reference's) always; otherwise, unless `mapping_busy`, one when
    the tracked points fell below ``keyframe_tracked_ratio`` x the reference's or the baseline ratio
    reached ``keyframe_baseline_ratio``."""
    if frames_since < cfg.keyframe_min_frames:
        return False
    urgent = (frames_since >= cfg.keyframe_max_frames or n_tracks < cfg.keyframe_min_tracks
              or n_mapped < cfg.keyframe_weak_ratio * n_mapped_ref)
    if urgent:
        return True
    if mapping_busy:
        return False
    return n_mapped < cfg.keyframe_tracked_ratio * n_mapped_ref or baseline_ratio >= cfg.keyframe_baseline_ratio


def reference_count(m: Map, live_point_ids: np.ndarray, min_observations: int) -> tuple:
    """(reference keyframe id, its count) for ``keyframe_reference: covisible``: the keyframe that
    observes the most of `live_point_ids` (the live tracks' map points; ties: the newest), and the
    number of its map points observed by at least min(`min_observations`, keyframes in the map)
    keyframes. (-1, 0) for an empty map."""
    kfs = m.keyframe_list()
    if not kfs:
        return -1, 0
    pos, pid = m.point_id_table(kfs)
    seen = np.bincount(pos[(pid >= 0) & np.isin(pid, live_point_ids)], minlength=len(kfs))
    best = len(kfs) - 1 - int(np.argmax(seen[::-1]))
    ref = kfs[best]
    mine = ref.point_id[ref.point_id >= 0]
    idx, ok = m.points.index(mine)
    n_obs = m.observation_counts()
    return ref.id, int((n_obs[idx[ok]] >= min(min_observations, len(kfs))).sum())


def cull_redundant_keyframes(m: Map, fraction: float, observers: int) -> list:
    """ORB-SLAM's KeyFrameCulling: remove (and return, oldest first) each keyframe other than the
    newest and the oldest of the map whose map points are at least `fraction` observed by
    `observers` or more other keyframes still in the map. Keyframes are checked oldest first, each
    against the map as the removals before it left it (two keyframes redundant only with each other:
    one stays). Their observations go with them; the points stay (point culling follows)."""
    kfs = m.keyframe_list()
    if fraction <= 0 or len(kfs) < 3:
        return []
    n_obs = m.observation_counts()
    removed = []
    for kf in kfs[1:-1]:
        idx, ok = m.points.index(kf.point_id[kf.point_id >= 0])
        idx = idx[ok]
        if len(idx) == 0 or (n_obs[idx] - 1 >= observers).mean() < fraction:
            continue
        np.subtract.at(n_obs, idx, 1)
        removed.append(m.keyframes.pop(kf.id))
    return removed


@dataclass
class NewPoints:
    """Triangulation outcome: track ids that got a point and the point ids; track ids rejected
    (consistent parallax but failed the checks: likely wrong tracks)."""

    track_ids: np.ndarray
    point_ids: np.ndarray
    rejected_tracks: np.ndarray


def _origins(m: Map, kf: Keyframe, track_ids: np.ndarray):
    """(origin keyframe per track (list of Keyframe|None), row in it (K,)): the oldest keyframe in
    the map other than `kf` that has a measured observation of the track."""
    origin = np.full(len(track_ids), -1)
    row = np.zeros(len(track_ids), np.int64)
    kfs = [k for k in m.keyframe_list() if k.id != kf.id]
    for pos, other in enumerate(kfs):
        r, found = other.rows_of_tracks(track_ids)
        found &= origin < 0
        if found.any():
            found[found] &= ~other.pending_cov[r[found]]
            origin[found] = pos
            row[found] = r[found]
    return kfs, origin, row


def triangulate_new_points(m: Map, kf: Keyframe, K, cfg: MappingConfig, chi2_max: float) -> NewPoints:
    """Create map points from the candidate tracks of keyframe `kf` (see the module docstring)."""
    empty = np.zeros(0, np.int64)
    rows = np.flatnonzero((kf.point_id < 0) & ~kf.pending_cov)
    if len(rows) == 0:
        return NewPoints(empty, empty, empty)
    tids = kf.track_id[rows]
    kfs, origin, orow = _origins(m, kf, tids)
    have = origin >= 0
    rows, tids, origin, orow = rows[have], tids[have], origin[have], orow[have]
    if len(rows) == 0:
        return NewPoints(empty, empty, empty)
    T1 = np.stack([k.T_cw for k in kfs])[origin]
    flat = np.cumsum([0] + [len(k.uv) for k in kfs])[origin] + orow  # row in the stacked keyframe arrays
    uv1 = np.concatenate([k.uv for k in kfs])[flat]
    floor = cfg.new_point_min_variance_px2
    info1 = floored_information(np.concatenate([k.cov for k in kfs])[flat], floor)
    uv2, info2 = kf.uv[rows], floored_information(kf.cov[rows], floor)
    X = tri.triangulate(T1, kf.T_cw, uv1, uv2, K)
    consistent, parallax = tri.check_points(T1, kf.T_cw, X, uv1, uv2, info1, info2, K, chi2_max=chi2_max,
                                            min_parallax_deg=cfg.new_point_min_parallax_deg)
    new = consistent & parallax
    rejected = parallax & ~consistent
    if not new.any():
        return NewPoints(empty, empty, tids[rejected])
    Xn = X[new]
    d1 = Xn - tri.camera_centre(T1[new])
    d2 = Xn - kf.centre
    normal = d1 / np.linalg.norm(d1, axis=1, keepdims=True) + d2 / np.linalg.norm(d2, axis=1, keepdims=True)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    pids = m.points.add(Xn, kf.id, normal)
    new_tids = tids[new]
    for other in m.keyframe_list():
        r, found = other.rows_of_tracks(new_tids)
        found[found] &= ~other.pending_cov[r[found]]
        if not found.any():
            continue
        chi2, _ = tri.reprojection_chi2(other.T_cw, Xn[found], other.uv[r[found]],
                                        floored_information(other.cov[r[found]], floor), K)
        ok = chi2 <= chi2_max
        other.point_id[r[found][ok]] = pids[found][ok]
    return NewPoints(new_tids, pids, tids[rejected])


@dataclass
class LocalBAResult:
    """Keyframe ids optimised and fixed, observations used / removed as outliers, BA cost and time."""

    free: list
    fixed: list
    n_observations: int
    n_outliers: int
    cost_initial: float
    cost_final: float
    time_s: float


def local_window(m: Map, kf: Keyframe, cfg: MappingConfig):
    """(free keyframes, fixed keyframes, local point ids (sorted)) for the local BA around `kf`."""
    covis = m.covisibility(kf)
    best = sorted(covis, key=lambda i: (-covis[i], -i))[: cfg.window - 1]
    window = sorted([kf.id] + best)
    local = np.unique(np.concatenate([m.keyframes[i].point_id for i in window]))
    local = local[local >= 0]
    outside = [other for i, other in m.keyframes.items() if i not in window]
    pos, pid = m.point_id_table(outside)
    sees_local = np.bincount(pos[np.isin(pid, local)], minlength=len(outside)) > 0
    fixed = sorted(other.id for other, sees in zip(outside, sees_local) if sees)
    free = [i for i in window]
    while len(fixed) < cfg.min_fixed_keyframes and len(free) > 1:
        fixed.append(free.pop(0))
    return [m.keyframes[i] for i in free], [m.keyframes[i] for i in sorted(fixed)], local


@dataclass
class LocalBAProblem:
    """A local BA copied out of the map, so that a worker may solve it while the map changes.
    ``keyframe_ids`` (M,): the free keyframes first (``n_free``), then the fixed ones;
    ``point_ids`` (P,) sorted; ``job``: the keyword arguments of `solve_ba` (poses T_cw (M, 4, 4),
    points (P, 3) world, observations by position in those two arrays)."""

    keyframe_ids: np.ndarray
    n_free: int
    point_ids: np.ndarray
    job: dict


def prepare_local_ba(m: Map, kf: Keyframe, K, cfg: MappingConfig) -> LocalBAProblem | None:
    """The local BA around `kf` (see the module docstring); None when it has nothing to optimise."""
    free, fixed, local = local_window(m, kf, cfg)
    kfs = free + fixed
    if len(local) == 0 or not free:
        return None
    kpos, _, pid, uv, info = m.observations(kfs, local)
    idx, _ = m.points.index(local)
    job = dict(T_cw=np.stack([k.T_cw for k in kfs]), points=m.points.xyz[idx], cam_idx=kpos,
               pt_idx=np.searchsorted(local, pid), uv=uv, info=info, K=np.array(K, np.float64),
               fixed=tuple(range(len(free), len(kfs))), huber=cfg.huber, max_iters=cfg.ba_iterations,
               reject_outliers=True, invalid_info="reject")
    return LocalBAProblem(np.array([k.id for k in kfs], np.int64), len(free), local, job)


def apply_local_ba(m: Map, problem: LocalBAProblem, out: dict) -> LocalBAResult:
    """Write a solved `problem` (`run_solver`'s dict) into the map BY ID: the free keyframes' poses
    and the points still in the map; outlier observations are detached where the keyframe (still in
    the map) observes the same point; normals of those points are updated. Keyframes, points and
    observations added or removed since `prepare_local_ba` are left as they are."""
    free_ids = problem.keyframe_ids[: problem.n_free]
    for kid, T_new in zip(free_ids, out["T_cw"][: problem.n_free]):
        if kid in m.keyframes:
            m.keyframes[kid].T_cw = orthonormalised(T_new)
    idx, alive = m.points.index(problem.point_ids)
    m.points.xyz[idx[alive]] = out["points"][alive]
    bad = ~np.asarray(out["inliers"], bool)
    bad_kf = problem.keyframe_ids[problem.job["cam_idx"][bad]]
    bad_pid = problem.point_ids[problem.job["pt_idx"][bad]]
    for kid in np.unique(bad_kf):
        if kid in m.keyframes:
            kf = m.keyframes[kid]
            m.detach(kf, np.flatnonzero(np.isin(kf.point_id, bad_pid[bad_kf == kid])))
    m.update_normals(problem.point_ids[alive])
    return LocalBAResult(free_ids.tolist(), problem.keyframe_ids[problem.n_free:].tolist(), len(bad),
                         int(bad.sum()), float(out["cost_initial"]), float(out["cost_final"]), float(out["time_s"]))


def local_bundle_adjustment(m: Map, kf: Keyframe, K, cfg: MappingConfig) -> LocalBAResult | None:
    """Optimise the window around `kf` now: update poses and points, detach outlier observations."""
    problem = prepare_local_ba(m, kf, K, cfg)
    if problem is None:
        return None
    return apply_local_ba(m, problem, run_solver(problem.job))
