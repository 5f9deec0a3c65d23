"""The map: keyframes with their observations, map points, covisibility, culling, a memory bound.

Ids are increasing integers (keyframes and points each have their own counter); arrays indexed by
id are kept sorted, so lookups are `np.searchsorted`. A keyframe stores one row per feature track
alive when it was taken: ``track_id``, undistorted pixels ``uv``, covariance ``cov`` and information
``info`` = cov^-1 (undistorted px², px^-2), and ``point_id`` (-1 while the track has no map point).
Rows are sorted by track id, as tracks are. Only the newest ``max_keyframes`` keyframes keep their
observations; older ones leave the map (the caller has already written their poses).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from momentba_plugin.vo import triangulation as tri


@dataclass
class Keyframe:
    """A keyframe. ``T_cw`` world -> camera (4, 4); observation arrays as the module docstring."""

    id: int
    frame_index: int
    timestamp: float
    T_cw: np.ndarray
    track_id: np.ndarray
    uv: np.ndarray
    cov: np.ndarray
    info: np.ndarray
    point_id: np.ndarray
    #: rows whose covariance is not yet known (tracks born here: filled at the next frame)
    pending_cov: np.ndarray = field(default=None)

    def __post_init__(self):
        if self.pending_cov is None:
            self.pending_cov = np.zeros(len(self.track_id), bool)

    @property
    def centre(self) -> np.ndarray:
        return tri.camera_centre(self.T_cw)

    def rows_of_tracks(self, track_ids: np.ndarray):
        """(rows, found) for track ids (K,): row index in this keyframe and whether it exists."""
        rows = np.searchsorted(self.track_id, track_ids)
        rows = np.minimum(rows, max(len(self.track_id) - 1, 0))
        found = (self.track_id[rows] == track_ids) if len(self.track_id) else np.zeros(len(track_ids), bool)
        return rows, found

    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.track_id, self.uv, self.cov, self.info, self.point_id, self.pending_cov))


class MapPoints:
    """Map points as parallel arrays sorted by id: ``xyz`` (P, 3) world metres (map units),
    ``normal`` (P, 3) mean viewing direction, ``ref_kf`` / ``created_kf`` keyframe ids, and the
    counters ``visible`` (frames whose tracking tried the point) and ``found`` (frames where it was
    a pose inlier), ORB-SLAM's found ratio."""

    def __init__(self):
        self.id = np.zeros(0, np.int64)
        self.xyz = np.zeros((0, 3))
        self.normal = np.zeros((0, 3))
        self.ref_kf = np.zeros(0, np.int64)
        self.created_kf = np.zeros(0, np.int64)
        self.visible = np.zeros(0, np.int64)
        self.found = np.zeros(0, np.int64)
        self._next = 0

    def __len__(self) -> int:
        return len(self.id)

    def add(self, xyz: np.ndarray, kf_id: int, normal: np.ndarray) -> np.ndarray:
        """Append points (K, 3) created in keyframe `kf_id`; returns their new ids (K,)."""
        k = len(xyz)
        ids = np.arange(self._next, self._next + k, dtype=np.int64)
        self._next += k
        self.id = np.concatenate([self.id, ids])
        self.xyz = np.concatenate([self.xyz, xyz])
        self.normal = np.concatenate([self.normal, normal])
        self.ref_kf = np.concatenate([self.ref_kf, np.full(k, kf_id, np.int64)])
        self.created_kf = np.concatenate([self.created_kf, np.full(k, kf_id, np.int64)])
        self.visible = np.concatenate([self.visible, np.ones(k, np.int64)])
        self.found = np.concatenate([self.found, np.ones(k, np.int64)])
        return ids

    def index(self, ids: np.ndarray):
        """(index (K,), exists (K,)) of point ids in the arrays."""
        ids = np.asarray(ids, np.int64)
        if len(self.id) == 0:
            return np.zeros(len(ids), np.int64), np.zeros(len(ids), bool)
        idx = np.minimum(np.searchsorted(self.id, ids), len(self.id) - 1)
        return idx, self.id[idx] == ids

    def remove(self, ids: np.ndarray) -> None:
        """Delete the points with these ids (unknown ids are ignored)."""
        keep = ~np.isin(self.id, ids)
        for name in ("id", "xyz", "normal", "ref_kf", "created_kf", "visible", "found"):
            setattr(self, name, getattr(self, name)[keep])

    def count(self, ids: np.ndarray, found: np.ndarray) -> None:
        """Tracking statistics: every id in `ids` was visible, those with `found` were inliers."""
        idx, ok = self.index(ids)
        self.visible += np.bincount(idx[ok], minlength=len(self.id))
        self.found += np.bincount(idx[ok & found], minlength=len(self.id))

    def nbytes(self) -> int:
        return sum(getattr(self, n).nbytes for n in ("id", "xyz", "normal", "ref_kf", "created_kf", "visible", "found"))


class Map:
    """Keyframes (dict id -> Keyframe, insertion = id order) and map points."""

    def __init__(self, max_keyframes: int = 30):
        self.keyframes: dict = {}
        self.points = MapPoints()
        self.max_keyframes = int(max_keyframes)
        self._next_kf = 0

    # ---------------------------------------------------------------------------------- keyframes
    def add_keyframe(self, frame_index, timestamp, T_cw, track_id, uv, cov, info, point_id, pending_cov=None) -> Keyframe:
        kf = Keyframe(self._next_kf, int(frame_index), float(timestamp), np.array(T_cw, np.float64),
                      np.asarray(track_id, np.int64), np.asarray(uv, np.float64), np.asarray(cov, np.float64),
                      np.asarray(info, np.float64), np.asarray(point_id, np.int64).copy(), pending_cov)
        self.keyframes[kf.id] = kf
        self._next_kf += 1
        return kf

    @property
    def newest(self) -> Keyframe:
        return self.keyframes[next(reversed(self.keyframes))]

    def keyframe_list(self) -> list:
        return list(self.keyframes.values())

    # ---------------------------------------------------------------------------------- observations
    def observations(self, kfs, point_ids=None):
        """Observations of map points in keyframes `kfs` as flat arrays
        (kf_pos (O,) position in `kfs`, row (O,), point_id (O,), uv (O, 2), info (O, 2, 2));
        restricted to `point_ids` (sorted) when given."""
        parts = []
        for k, kf in enumerate(kfs):
            rows = np.flatnonzero(kf.point_id >= 0)
            if point_ids is not None and len(rows):
                pos = np.minimum(np.searchsorted(point_ids, kf.point_id[rows]), max(len(point_ids) - 1, 0))
                rows = rows[point_ids[pos] == kf.point_id[rows]] if len(point_ids) else rows[:0]
            parts.append((np.full(len(rows), k), rows, kf.point_id[rows], kf.uv[rows], kf.info[rows]))
        if not parts:
            return np.zeros(0, int), np.zeros(0, int), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2))
        return tuple(np.concatenate(a) for a in zip(*parts))

    def point_id_table(self, kfs=None):
        """Every row of keyframes `kfs` (default: all, in id order) stacked: (position in `kfs` (R,),
        point id (R,), -1 where none). One table instead of a loop over keyframes."""
        kfs = self.keyframe_list() if kfs is None else kfs
        if not kfs:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        sizes = [len(kf.point_id) for kf in kfs]
        return np.repeat(np.arange(len(kfs)), sizes), np.concatenate([kf.point_id for kf in kfs])

    def observation_counts(self) -> np.ndarray:
        """(P,) number of keyframes (kept in the map) observing each point."""
        ids = [kf.point_id[kf.point_id >= 0] for kf in self.keyframes.values()]
        if not ids or len(self.points) == 0:
            return np.zeros(len(self.points), np.int64)
        idx, ok = self.points.index(np.concatenate(ids))
        return np.bincount(idx[ok], minlength=len(self.points))

    def detach(self, kf: Keyframe, rows: np.ndarray) -> None:
        """Remove the observations at `rows` of `kf` (their point ids become -1)."""
        kf.point_id[rows] = -1

    def remove_points(self, ids: np.ndarray) -> None:
        """Delete points and every keyframe observation of them."""
        ids = np.unique(np.asarray(ids, np.int64))
        if len(ids) == 0:
            return
        kfs = self.keyframe_list()
        _, pid = self.point_id_table(kfs)
        gone = np.isin(pid, ids)
        for kf, part in zip(kfs, np.split(gone, np.cumsum([len(k.point_id) for k in kfs])[:-1])):
            kf.point_id[part] = -1
        self.points.remove(ids)

    # ---------------------------------------------------------------------------------- covisibility
    def covisibility(self, kf: Keyframe) -> dict:
        """{keyframe id: number of map points shared with `kf`} for the other keyframes."""
        mine = np.unique(kf.point_id[kf.point_id >= 0])
        if not len(mine):
            return {}
        kfs = [other for other in self.keyframes.values() if other.id != kf.id]
        pos, pid = self.point_id_table(kfs)
        shared = np.bincount(pos[np.isin(pid, mine)], minlength=len(kfs))
        return {other.id: int(n) for other, n in zip(kfs, shared) if n}

    def update_normals(self, ids: np.ndarray) -> None:
        """Normals of points `ids`: mean unit direction from the observing keyframes' centres."""
        if len(ids) == 0:
            return
        kfs = self.keyframe_list()
        pos, pid = self.point_id_table(kfs)
        idx, ok = self.points.index(pid)
        ok &= pid >= 0
        centres = np.stack([kf.centre for kf in kfs]) if kfs else np.zeros((0, 3))
        d = self.points.xyz[idx[ok]] - centres[pos[ok]]
        d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
        acc = np.zeros((len(self.points), 3))
        for c in range(3):  # keyframe order within each point, as one sum per keyframe would give
            acc[:, c] = np.bincount(idx[ok], weights=d[:, c], minlength=len(self.points))
        idx, ok = self.points.index(ids)
        n = acc[idx[ok]]
        self.points.normal[idx[ok]] = n / (np.linalg.norm(n, axis=1, keepdims=True) + 1e-12)

    # ---------------------------------------------------------------------------------- culling
    def cull_points(self, newest_kf_id: int, found_ratio: float, live_point_ids: np.ndarray) -> np.ndarray:
        """ORB-SLAM's MapPointCulling: delete points with found/visible < found_ratio, and points
        created two or more keyframes ago seen by at most 2 keyframes; also points no keyframe in
        the map observes that no live track carries. Returns the ids removed."""
        P = self.points
        n_obs = self.observation_counts()
        ratio_bad = P.found < found_ratio * P.visible
        few_obs = (newest_kf_id - P.created_kf >= 2) & (n_obs <= 2)
        orphan = (n_obs == 0) & ~np.isin(P.id, live_point_ids)
        bad = P.id[ratio_bad | few_obs | orphan]
        self.remove_points(bad)
        return bad

    def forget_old_keyframes(self) -> list:
        """Drop the oldest keyframes beyond `max_keyframes`; returns the dropped keyframes."""
        dropped = []
        while len(self.keyframes) > self.max_keyframes:
            oldest = next(iter(self.keyframes))
            dropped.append(self.keyframes.pop(oldest))
        return dropped

    def nbytes(self) -> int:
        """Memory held by the map's arrays (bytes)."""
        return self.points.nbytes() + sum(kf.nbytes() for kf in self.keyframes.values())
