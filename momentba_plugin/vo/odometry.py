"""`VisualOdometry`: the monocular VO host (ORB-SLAM-style, loop closure off) around a similarity
tracker and the anisotropic BA.

States: INITIALISING (tracks from a reference frame, two-view initialisation tried at every frame)
and TRACKING (constant-velocity prediction, tracker, pose-only optimisation, keyframes with local
mapping). Every frame the tracker matches the live tracks against the previous frame (default,
`tracking.match_against: previous`: image motion and appearance change stay those of one frame) or
against the reference image (`keyframe`: the newest keyframe, or the initialisation's reference
frame), with search centres from the predicted pose: mapped tracks at their point's
projection, candidates at their last position moved by the predicted motion at the median depth.

When tracking is lost (fewer than ``tracking.min_inliers`` pose inliers) the state becomes LOST and
the map is kept: that frame and each following one is matched against the newest keyframes first
(vo/relocalisation.py: tracker from the keyframe's keypoints, PnP + RANSAC, pose-only). A
relocalised frame becomes a keyframe of the same map (same scale) and tracking resumes from it.
Beside it, the initialisation of a possible new map runs from the last tracked frame (its
tracks followed frame by frame; a reference that loses its tracks is replaced by the current
frame), but its two-view step is tried only once ``relocalisation.max_lost_frames`` frames failed
to relocalise (0: no relocalisation, a new initialisation at once). When it succeeds the old map
is given up, and the new map is placed at its reference frame's pose (the last tracked pose, or
extrapolated from the last good poses) with the scale chosen so the first new motion has the
median speed of the last tracked steps. Frames between a reference and the frame that initialises
get their poses afterwards (pose-only against the new map), so waiting costs no frames while the
reference keeps its tracks.

Local BA: synchronous by default (inside the keyframe step). With ``mapping.pipelined_ba`` the
keyframe step inserts the keyframe, triangulates, copies the BA window out (`prepare_local_ba`) and
hands it to a worker (vo/mapping_worker.py), rebases the tracks and returns; the next processed
frame runs its tracker step (search centres predicted from the pre-BA map: the part that overlaps
with the BA), then waits for the result and applies it (`_apply_pending`: by keyframe / point id,
then the culling and the memory bound that follow a BA), predicts its pose again from the refined
keyframe and only then runs pose-only, the loss test and the keyframe decision against the refined
map, as without the pipeline. The wait sits at that fixed point of every frame, so the output is the
same whatever the worker's timing. The keyframe frame's pose is written after its BA, i.e. together
with the next frame's; `finish()` applies a pending result.

Each call of `process(frame)` returns the frame's ``T_wc`` (camera -> world) written in that call,
or None (not tracked, waiting for initialisation, or a pipelined keyframe whose pose comes with the
next frame), and queues the poses it produced (possibly several, in frame order) for `pop_poses()`;
keyframes that leave the map are queued for `pop_keyframes()` with their final poses (`finish()`
releases the rest and stops the worker).
"""
from __future__ import annotations

import logging
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field, replace
from typing import Optional

import cv2
import numpy as np

from momentba_plugin.ba import solve_ba
from momentba_plugin.geometry.lie import se3_inverse
from momentba_plugin.vo import local_mapping as lm
from momentba_plugin.vo import triangulation as tri
from momentba_plugin.vo.config import VOConfig
from momentba_plugin.vo.initializer import initialize_two_view
from momentba_plugin.vo.map import Map
from momentba_plugin.vo.mapping_worker import make_worker
from momentba_plugin.vo.measurements import floored_information, isotropic_part, to_undistorted
from momentba_plugin.vo.poses import orthonormalised, power
from momentba_plugin.vo.relocalisation import Relocaliser
from momentba_plugin.vo.tracking import optimise_pose, search_centres, track_into
from momentba_plugin.vo.tracks import Tracks

log = logging.getLogger(__name__)

INITIALISING, TRACKING, LOST = "initialising", "tracking", "lost"
#: tracked steps whose median speed carries the scale over to a new map
SPEED_WINDOW = 10


@dataclass
class Anchor:
    """Where a new map goes in the output world: ``T_wc`` of its reference frame and the speed
    (world units per frame) that fixes its scale; speed None keeps the map's own scale (first map)."""

    T_wc: np.ndarray
    speed: Optional[float]
    kind: str  # 'origin' | 'last-tracked' | 'extrapolated'


@dataclass
class _InitState:
    frame_index: int
    timestamp: float
    anchor: Anchor
    n_start: int
    uv: np.ndarray = None          # (N, 2) undistorted reference positions, rows = tracks at start
    track_id: np.ndarray = None
    cov: np.ndarray = None
    info: np.ndarray = None
    have_cov: bool = False
    history: list = field(default_factory=list)  # (frame_index, timestamp, track_id, uv, info)


@dataclass
class _PendingBA:
    """A local BA handed to the worker at keyframe `kf` (frame `index`, `timestamp`), not yet
    applied; ``T_kf`` is the keyframe's pose (T_cw) it was prepared with (written for that frame if
    the worker fails)."""

    kf_id: int
    index: int
    timestamp: float
    T_kf: np.ndarray
    problem: lm.LocalBAProblem


@dataclass
class PreparedFrame:
    """A frame after `VisualOdometry.prepare`: what `process` takes in place of the `Frame`."""

    index: int
    timestamp: float
    image: object          # what the tracker takes (a prepared handle when it has `prepare`)
    grey: np.ndarray       # uint8 (H, W)
    prepare_s: float = 0.0  # seconds `prepare` took, on whichever thread ran it


def _grey(image: np.ndarray) -> np.ndarray:
    """uint8 grey (H, W) of a grey or RGB image."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.shape[2] == 3 else img[..., 0]
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


class VisualOdometry:
    """Monocular VO. ``camera``: the sequence's PinholeCamera (with its distortion); ``config``:
    VOConfig; ``tracker``: an object with detect/track (built from config.frontend when None)."""

    def __init__(self, camera, config: VOConfig | None = None, tracker=None):
        self.camera = camera
        self.config = config or VOConfig()
        self.K = camera.params
        if tracker is None:
            from momentba_plugin.frontend import make_frontend

            fe = self.config.frontend
            tracker = make_frontend(fe.kind, fe.num_features, fe.covariance, **fe.options)
        self.tracker = tracker
        #: covariance calibration (FrontendConfig.calibration) of a similarity tracker's moments, for
        #: the tracker's own kind and covariance mode (None for other front-ends and modes)
        kind, mode = getattr(tracker, "kind", None), getattr(getattr(tracker, "covariance", None), "kind", None)
        self._calibration = replace(self.config.frontend, kind=kind, covariance=mode).calibration_parameters()
        self.state = INITIALISING
        self.map = Map(self.config.mapping.max_keyframes)
        self.tracks = Tracks()
        self.timings = defaultdict(float)
        self.counters = defaultdict(int)
        self.maps: list = []           # one record per map: start frame, model, anchor kind, ...
        self.timestamps: list = []
        self.poses: list = []          # T_wc per emitted frame
        self.frame_indices: list = []
        self._pending_poses: list = []
        self._pending_keyframes: list = []
        self._init: Optional[_InitState] = None
        self._prev: Optional[PreparedFrame] = None
        self._ref_image = None         # the image the live tracks are matched against
        self._T_last = None            # T_cw of the last tracked frame (index _last_index)
        self._T_before = None          # T_cw of the tracked frame before it (index _before_index)
        self._last_index = -1
        self._before_index = -1
        #: camera speeds (world units per frame) of the last tracked steps: their median scales a
        #: new map after a loss (one step's speed is too noisy)
        self._speeds = deque(maxlen=SPEED_WINDOW)
        self._since_kf = 0
        self._mapped_at_kf = 0
        self._cov_sum = np.zeros(3)    # trace, anisotropy, count of the measurements used
        self._frame_to_world = np.eye(4)
        #: the pipelined local BA's worker (started here: a process imports while the map initialises)
        self._worker = make_worker(self.config.mapping.ba_worker) if self.config.mapping.pipelined_ba else None
        self._pending: Optional[_PendingBA] = None
        self._relocaliser = Relocaliser(self.config.relocalisation, self.config.tracking, tracker, camera,
                                        self._calibration)
        self._failed_relocalisations = 0   # frames in a row since the loss that did not relocalise
        self.relocalised_frames: list = []  # frame indices where relocalisation succeeded

    # ------------------------------------------------------------------------------ public surface
    @property
    def trajectory(self):
        """(timestamps (M,), T_wc (M, 4, 4), frame indices (M,)) of every frame with a pose."""
        T = np.stack(self.poses) if self.poses else np.zeros((0, 4, 4))
        return np.asarray(self.timestamps, float), T, np.asarray(self.frame_indices, int)

    def pop_poses(self) -> list:
        """[(frame_index, timestamp, T_wc)] produced since the last call, in frame order."""
        out, self._pending_poses = self._pending_poses, []
        return out

    def pop_keyframes(self) -> list:
        """[(keyframe id, frame_index, timestamp, T_wc)] of keyframes that left the map."""
        out, self._pending_keyframes = self._pending_keyframes, []
        return out

    def finish(self) -> None:
        """Apply a pending local BA, stop the worker, and release the keyframes still in the map
        (their final poses) to `pop_keyframes`. If the worker fails, the keyframe frame's pose-only
        pose is written, the keyframes released and the SolverError raised."""
        try:
            if self._pending is not None:
                self._apply_pending_timed()
        finally:
            self.close()
            self._retire(self.map.keyframe_list())
            self.map.keyframes.clear()

    def close(self) -> None:
        """Stop the mapping worker, if any (idempotent; `finish` calls it)."""
        if self._worker is not None:
            self._worker.close()

    def worker_report(self) -> Optional[dict]:
        """The pipelined BA's worker: kind, seconds from launch to ready (process; None before its
        first result), seconds spent pickling / piping jobs and answers; None without a worker."""
        if self._worker is None:
            return None
        return {"kind": self._worker.kind, "start_s": self._worker.started_s, "transfer_s": self._worker.transfer_s,
                "jobs": self.counters["ba_jobs"]}

    def prepare(self, frame) -> PreparedFrame:
        """The per-image work of one `Frame` (timestamp, image, index): grey conversion and the
        tracker's `prepare` (pyramid, network). It reads no state of the odometry, so it may run on
        another thread while `process` runs on this one (vo/frame_source.py reads ahead with it)."""
        t0 = time.perf_counter()
        grey = _grey(frame.image)
        image = self.tracker.prepare(grey) if hasattr(self.tracker, "prepare") else grey
        return PreparedFrame(int(frame.index), float(frame.timestamp), image, grey, time.perf_counter() - t0)

    def process(self, frame) -> Optional[np.ndarray]:
        """Process one `Frame` (timestamp, image, index), or the `PreparedFrame` that `prepare`
        made of it; returns its T_wc (4, 4) when written in this call, else None (see the module
        docstring). The output is the same either way."""
        cur = frame if isinstance(frame, PreparedFrame) else self.prepare(frame)
        self.timings["prepare"] += cur.prepare_s
        n_before = len(self.frame_indices)
        if self.state == INITIALISING:
            self._initialise(cur)
        elif self.state == LOST:
            self._relocalise(cur)
        else:
            self._track(cur)
        self._prev = cur
        self.counters["frames"] += 1
        if len(self.frame_indices) > n_before and self.frame_indices[-1] == cur.index:
            return self.poses[-1]
        return None

    def statistics(self) -> dict:
        tr, an, n = self._cov_sum
        return {"measurements": int(n), "trace_mean_px2": float(tr / n) if n else None,
                "anisotropy_mean": float(an / n) if n else None}

    # ------------------------------------------------------------------------------ helpers
    def _emit(self, index: int, timestamp: float, T_cw: np.ndarray) -> None:
        T_wc = se3_inverse(T_cw)
        self.timestamps.append(timestamp)
        self.poses.append(T_wc)
        self.frame_indices.append(index)
        self._pending_poses.append((index, timestamp, T_wc))

    def _retire(self, kfs) -> None:
        for kf in kfs:
            self._pending_keyframes.append((kf.id, kf.frame_index, kf.timestamp, se3_inverse(kf.T_cw)))

    def _measure_stats(self, cov: np.ndarray) -> None:
        if len(cov) == 0:
            return
        a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
        half = np.sqrt(0.25 * (a - d) ** 2 + b * b)
        an = np.sqrt((0.5 * (a + d) + half) / np.maximum(0.5 * (a + d) - half, 1e-12))
        self._cov_sum += (float((a + d).sum()), float(an.sum()), len(cov))

    def _detect(self, image, mask=None):
        t0 = time.perf_counter()
        kps = np.asarray(self.tracker.detect(image, mask=mask), np.float64).reshape(-1, 2)
        self.timings["detect"] += time.perf_counter() - t0
        return kps

    def _free_mask(self) -> Optional[np.ndarray]:
        """(H, W) bool: True farther than min_distance_px from every live track (None: no tracks)."""
        if len(self.tracks) == 0:
            return None
        H, W = self.camera.height, self.camera.width
        occ = np.zeros((H, W), np.uint8)
        p = np.round(self.tracks.uv_d).astype(int)
        keep = (p[:, 0] >= 0) & (p[:, 0] < W) & (p[:, 1] >= 0) & (p[:, 1] < H)
        occ[p[keep, 1], p[keep, 0]] = 1
        r = max(int(round(self.config.frontend.min_distance_px)), 0)
        if r:
            occ = cv2.dilate(occ, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        return occ == 0

    def _new_tracks(self, image, limit: int) -> np.ndarray:
        """Detect features away from the live tracks and start up to `limit` tracks; returns their ids."""
        if limit <= 0:
            return np.zeros(0, np.int64)
        kps = self._detect(image, self._free_mask())[:limit]
        uv, _, _, ok = to_undistorted(self.camera, kps, np.broadcast_to(np.eye(2), (len(kps), 2, 2)))
        kps, uv = kps[ok], uv[ok]
        return self.tracks.add(kps, uv, np.broadcast_to(np.eye(2), (len(kps), 2, 2)).copy())

    def _point_rows(self):
        """(index in the map's point arrays (N,), has a map point (N,)) of the live tracks."""
        idx, has_point = self.map.points.index(self.tracks.point_id)
        return idx, has_point & (self.tracks.point_id >= 0)

    def _track_live(self, cur: PreparedFrame, T_pred, T_last, median_depth: float):
        """Tracker step for all live tracks (search centres from the predicted pose); returns the
        TrackedFrame, and the map-point lookups (idx, has_point)."""
        tr = self.tracks
        idx, has_point = self._point_rows()
        xyz = np.where(has_point[:, None], self.map.points.xyz[idx] if len(self.map.points) else 0.0, 0.0)
        if T_pred is None:
            predicted = tr.uv_d
        else:
            predicted = search_centres(self.camera, T_pred, T_last, tr.uv_d, tr.uv, xyz, has_point, median_depth)
        t0 = time.perf_counter()
        if self.config.tracking.match_against == "previous":
            ref_image, ref_uv_d = self._prev.image, tr.uv_d
        else:
            ref_image, ref_uv_d = self._ref_image, tr.ref_uv_d
        tf = track_into(self.tracker, ref_image, cur.image, ref_uv_d, predicted, self.camera,
                        self.config.tracking.border_px, self._calibration)
        self.timings["track"] += time.perf_counter() - t0
        return tf, idx, has_point

    # ------------------------------------------------------------------------------ initialisation
    def _start_init(self, ref: PreparedFrame, anchor: Anchor) -> None:
        """Make `ref` the reference frame of a new initialisation (its features become the tracks)."""
        self.tracks.clear()
        self._ref_image = ref.image
        self._new_tracks(ref.image, self.config.frontend.num_features)
        self._init = _InitState(ref.index, ref.timestamp, anchor, len(self.tracks),
                                self.tracks.uv.copy(), self.tracks.track_id.copy())

    def _set_last(self, index: int, T_cw: np.ndarray) -> None:
        """Record the pose of the newest tracked frame (the previous one becomes the velocity's base)."""
        self._T_before, self._before_index = self._T_last, self._last_index
        self._T_last, self._last_index = orthonormalised(T_cw), index
        if self._T_before is not None:
            step = np.linalg.norm(tri.camera_centre(self._T_last) - tri.camera_centre(self._T_before))
            self._speeds.append(step / (index - self._before_index))

    def _velocity(self) -> np.ndarray:
        """Constant-velocity motion per frame, V = T_cw[k] T_cw[k-1]^-1 (identity before two poses)."""
        if self._T_before is None:
            return np.eye(4)
        V = self._T_last @ se3_inverse(self._T_before)
        gap = self._last_index - self._before_index
        return V if gap == 1 else power(V, 1.0 / gap)

    def _predict(self, index: int) -> np.ndarray:
        """T_cw predicted at frame `index` from the last tracked pose at constant velocity."""
        steps = index - self._last_index
        V = self._velocity()
        return (V if steps == 1 else power(V, steps)) @ self._T_last

    def _anchor_at(self, index: int) -> Anchor:
        """Anchor for a reference at frame `index`: the last tracked pose moved on at the last
        velocity (exact when `index` is the last tracked frame); the origin before any map."""
        if self._T_last is None:
            return Anchor(np.eye(4), None, "origin")
        speed = float(np.median(self._speeds)) if self._speeds else float(np.linalg.norm(self._velocity()[:3, 3]))
        kind = "last-tracked" if index == self._last_index else "extrapolated"
        return Anchor(se3_inverse(self._predict(index)), speed, kind)

    def _initialise(self, cur: PreparedFrame) -> None:
        cfg = self.config.initializer
        st = self._init
        if st is None or len(self.tracks) == 0:
            self._start_init(cur, self._anchor_at(cur.index))
            return
        tf, _, _ = self._track_live(cur, None, None, 1.0)
        self.tracks.keep(tf.ok)
        self.tracks.update(tf.uv_d[tf.ok], tf.uv[tf.ok], tf.cov[tf.ok], tf.info[tf.ok])
        if not st.have_cov:
            # the reference keypoints' covariance: that of their first match (the patch's own ambiguity)
            rows = np.searchsorted(st.track_id, self.tracks.track_id)
            st.cov = np.broadcast_to(np.eye(2), (len(st.track_id), 2, 2)).copy()
            st.cov[rows] = self.tracks.cov
            st.info = np.linalg.inv(st.cov)
            st.have_cov = True
        st.history.append((cur.index, cur.timestamp, self.tracks.track_id.copy(), self.tracks.uv.copy(),
                           self.tracks.info.copy()))
        too_few = len(self.tracks) < max(cfg.min_track_fraction * st.n_start, cfg.min_matches)
        if too_few or cur.index - st.frame_index > cfg.max_frames:
            self.counters["init_restarts"] += 1
            self._start_init(cur, self._anchor_at(cur.index))
            return
        if self.state == LOST and self._failed_relocalisations < self.config.relocalisation.max_lost_frames:
            return  # the lost map may still relocalise: a new map only after max_lost_frames failures
        rows = np.searchsorted(st.track_id, self.tracks.track_id)
        t0 = time.perf_counter()
        info_ref = floored_information(st.cov[rows], cfg.min_variance_px2)
        info_cur = floored_information(self.tracks.cov, cfg.min_variance_px2)
        result = initialize_two_view(st.uv[rows], self.tracks.uv, info_ref, info_cur, self.K, cfg)
        self.timings["initialise"] += time.perf_counter() - t0
        self.counters["init_attempts"] += 1
        if not result.ok:
            log.debug("frame %d: initialisation from frame %d refused (%d of %d tracks): %s", cur.index,
                      st.frame_index, len(self.tracks), st.n_start, result.reason)
            self._last_init_reason = result.reason
            return
        if not self._build_map(cur, result, rows):
            return
        self.maps.append({"start_frame": st.frame_index, "initialised_at": cur.index, "model": result.model,
                          "ratio_h": result.ratio_h, "parallax_deg": result.parallax_deg,
                          "anchor": st.anchor.kind, "points": int(len(self.map.points))})
        log.info("frame %d: map initialised from frame %d (%s, R_H %.2f, parallax %.1f deg, %d points)",
                 cur.index, st.frame_index, result.model, result.ratio_h, result.parallax_deg, len(self.map.points))

    def _build_map(self, cur: PreparedFrame, result, rows) -> bool:
        """Two keyframes and the triangulated points from an accepted initialisation; initial BA,
        scale (median depth 1), anchoring in the output world, poses of the frames in between."""
        st, cfg_m = self._init, self.config.mapping
        tr = self.tracks
        good = result.good
        m = Map(cfg_m.max_keyframes)
        pid_ref = np.full(len(st.track_id), -1, np.int64)
        kf0 = m.add_keyframe(st.frame_index, st.timestamp, np.eye(4), st.track_id, st.uv, st.cov, st.info, pid_ref)
        kf1 = m.add_keyframe(cur.index, cur.timestamp, result.T_cw_2, tr.track_id, tr.uv, tr.cov, tr.info,
                             np.full(len(tr), -1, np.int64))
        X = result.points[good]
        d = X / np.linalg.norm(X, axis=1, keepdims=True)
        pids = m.points.add(X, kf1.id, d)
        kf0.point_id[rows[good]] = pids
        kf1.point_id[np.flatnonzero(good)] = pids
        # initial BA: both keyframes and all points, the reference fixed; the scale is reset after.
        # Weights: the covariances (their size only with initializer.ba_isotropic) +
        # initializer.ba_min_variance_px2 I. With two views and ~1 deg of parallax, weights that are
        # wrong in shape slide this BA into the rotation/translation ambiguity (TartanAir P000,
        # learned, calibrated anisotropic: 0.88 deg rotation error after the two-view fit, 2.33 deg
        # after a BA with the raw weights, 0.40 deg with the floor)
        cfg_i = self.config.initializer
        kpos, krows, pid, uv, _ = m.observations([kf0, kf1])
        cov = np.concatenate([kf.cov[krows[kpos == k]] for k, kf in enumerate((kf0, kf1))])  # rows in kpos order
        info = floored_information(isotropic_part(cov) if cfg_i.ba_isotropic else cov, cfg_i.ba_min_variance_px2)
        res = solve_ba(np.stack([kf0.T_cw, kf1.T_cw]), m.points.xyz, kpos, pid, uv, info, self.K, fixed=(0,),
                       huber=cfg_m.huber, max_iters=20, reject_outliers=True, invalid_info="reject")
        bad = ~np.asarray(res.inliers, bool)
        for pos, kf in enumerate((kf0, kf1)):
            m.detach(kf, krows[bad & (kpos == pos)])
        m.points.xyz = res.points
        kf1.T_cw = res.T_cw[1]
        counts = m.observation_counts()
        m.remove_points(m.points.id[counts < 2])
        if len(m.points) < self.config.initializer.min_triangulated:
            log.debug("frame %d: initialisation dropped: %d points after BA", cur.index, len(m.points))
            return False
        z = tri.camera_points(kf0.T_cw, m.points.xyz)[:, 2]
        if not (np.median(z) > 0):
            return False
        self._to_world(m, st, cur, 1.0 / np.median(z))
        if self.state == LOST:
            self._give_up_map(cur)
        self.map = m
        tr.point_id = kf1.point_id.copy()
        self._backfill(st, kf0, kf1)
        self.state = TRACKING
        self._since_kf = 0
        self._mapped_at_kf = int(tr.mapped.sum())
        self._rebase(cur)
        self._append_new_rows(kf1)
        self._relocaliser.remember(kf1.id, cur.image, cur.grey, tr.track_id, tr.uv_d)
        self._init = None
        return True

    def _to_world(self, m: Map, st: _InitState, cur: PreparedFrame, depth_scale: float) -> None:
        """Scale the new map (median depth 1, or the anchor's speed) and move it to the anchor pose."""
        kf0, kf1 = m.keyframe_list()[:2]
        s = depth_scale
        baseline = np.linalg.norm(kf1.centre - kf0.centre) * depth_scale
        if st.anchor.speed is not None and baseline > 0:
            s = depth_scale * st.anchor.speed * (cur.index - st.frame_index) / baseline
        T_wa = st.anchor.T_wc
        T_aw = se3_inverse(T_wa)
        m.points.xyz = (m.points.xyz * s) @ T_wa[:3, :3].T + T_wa[:3, 3]
        for kf in m.keyframe_list():
            T = kf.T_cw.copy()
            T[:3, 3] *= s
            kf.T_cw = T @ T_aw
        m.update_normals(m.points.id)

    def _backfill(self, st: _InitState, kf0, kf1) -> None:
        """Emit the reference (unless already emitted) and pose-only poses for the frames in between."""
        if not self.frame_indices or self.frame_indices[-1] < st.frame_index:
            self._emit(st.frame_index, st.timestamp, kf0.T_cw)
        V = kf1.T_cw @ se3_inverse(kf0.T_cw)
        span = max(kf1.frame_index - st.frame_index, 1)
        self._T_last = self._T_before = None
        self._set_last(st.frame_index, kf0.T_cw)
        for index, ts, tids, uv, info in st.history[:-1]:
            guess = power(V, (index - st.frame_index) / span) @ kf0.T_cw
            rows, found = kf1.rows_of_tracks(tids)
            pid = np.where(found, kf1.point_id[rows], -1)
            idx, ok = self.map.points.index(pid)
            ok &= pid >= 0
            T, inl = optimise_pose(guess, self.map.points.xyz[idx[ok]], uv[ok], info[ok], self.K,
                                   huber=self.config.tracking.huber, rounds=self.config.tracking.pose_rounds,
                                   iterations=self.config.tracking.pose_iterations)
            if inl.sum() < self.config.tracking.min_inliers:
                T = guess
            self._emit(index, ts, T)
            self._set_last(index, T)
        self._emit(kf1.frame_index, kf1.timestamp, kf1.T_cw)
        self._set_last(kf1.frame_index, kf1.T_cw)

    def _rebase(self, cur: PreparedFrame) -> None:
        """The new keyframe `cur` becomes the reference image; new features fill the free space."""
        self._ref_image = cur.image
        self.tracks.rebase()
        self._new_tracks(cur.image, self.config.frontend.num_features - len(self.tracks))

    def _append_new_rows(self, kf) -> None:
        """Add the tracks born at keyframe `kf` (not in its rows yet) with a pending covariance."""
        tr = self.tracks
        new = tr.track_id > (kf.track_id[-1] if len(kf.track_id) else -1)
        if not new.any():
            return
        n = int(new.sum())
        kf.track_id = np.concatenate([kf.track_id, tr.track_id[new]])
        kf.uv = np.concatenate([kf.uv, tr.uv[new]])
        kf.cov = np.concatenate([kf.cov, np.broadcast_to(np.eye(2), (n, 2, 2))])
        kf.info = np.concatenate([kf.info, np.broadcast_to(np.eye(2), (n, 2, 2))])
        kf.point_id = np.concatenate([kf.point_id, np.full(n, -1, np.int64)])
        kf.pending_cov = np.concatenate([kf.pending_cov, np.ones(n, bool)])

    # ------------------------------------------------------------------------------ tracking
    def _median_depth(self, T_cw) -> float:
        tr = self.tracks
        idx, ok = self.map.points.index(tr.point_id)
        ok &= tr.point_id >= 0
        if not ok.any():
            return 1.0
        z = tri.camera_points(T_cw, self.map.points.xyz[idx[ok]])[:, 2]
        z = z[z > 0]
        return float(np.median(z)) if len(z) else 1.0

    def _track(self, cur: PreparedFrame) -> None:
        cfg_t = self.config.tracking
        T_last = self._T_last
        T_pred = self._predict(cur.index)
        tf, idx, has_point = self._track_live(cur, T_pred, T_last, self._median_depth(T_last))
        if self._pending is not None:  # the fixed point where a pipelined BA is applied
            self._apply_pending_timed()
            T_pred = self._predict(cur.index)  # from the refined keyframe, as without the pipeline
            idx, has_point = self._point_rows()  # culling moved the points' rows
        newest = self.map.newest
        if newest.pending_cov.any():
            rows, found = newest.rows_of_tracks(self.tracks.track_id)
            fill = found & tf.ok & newest.pending_cov[rows]
            newest.cov[rows[fill]] = tf.cov[fill]
            newest.info[rows[fill]] = tf.info[fill]
            newest.pending_cov[:] = False  # rows not filled now never will be: their tracks died
        use = tf.ok & has_point
        t0 = time.perf_counter()
        T, inl = optimise_pose(T_pred, self.map.points.xyz[idx[use]], tf.uv[use], tf.info[use], self.K,
                               huber=cfg_t.huber, rounds=cfg_t.pose_rounds, iterations=cfg_t.pose_iterations)
        self.timings["pose"] += time.perf_counter() - t0
        self.map.points.count(self.tracks.point_id[use], inl)
        n_inl = int(inl.sum())
        log.debug("frame %d: %d tracks, %d followed, %d mapped followed, %d pose inliers", cur.index,
                  len(tf.ok), int(tf.ok.sum()), int(use.sum()), n_inl)
        if n_inl < cfg_t.min_inliers:
            self._lost(cur, f"{n_inl} pose inliers < {cfg_t.min_inliers} ({int(tf.ok.sum())} of {len(tf.ok)} "
                            f"tracks followed, {int(use.sum())} with map points)")
            return
        self._measure_stats(tf.cov[use][inl])
        # an outlier of one frame stays (5% of correct matches fail a 95% test); a gross one ends its track
        chi2, _ = tri.reprojection_chi2(T, self.map.points.xyz[idx[use]], tf.uv[use], tf.info[use], self.K)
        keep = tf.ok.copy()
        keep[np.flatnonzero(use)[chi2 > cfg_t.drop_chi2]] = False
        self.tracks.keep(keep)
        self.tracks.update(tf.uv_d[keep], tf.uv[keep], tf.cov[keep], tf.info[keep])
        self._set_last(cur.index, T)
        self._since_kf += 1
        if self._need_keyframe(T, newest):
            t0 = time.perf_counter()
            self._keyframe(cur)
            self.timings["mapping"] += time.perf_counter() - t0
            self._mapped_at_kf = int(self.tracks.mapped.sum())
        self._emit_unless_pending(cur)

    def _need_keyframe(self, T_cw: np.ndarray, newest) -> bool:
        """The keyframe decision at the current frame (pose `T_cw`) after the `newest` keyframe
        (lm.need_keyframe; the reference count as ``mapping.keyframe_reference`` says; local mapping
        busy for ``mapping.keyframe_busy_frames`` frames after a keyframe)."""
        cfg_m, tr = self.config.mapping, self.tracks
        if self._since_kf < cfg_m.keyframe_min_frames:
            return False
        n_mapped = int(tr.mapped.sum())
        if cfg_m.keyframe_reference == "covisible":
            _, n_ref = lm.reference_count(self.map, tr.point_id[tr.mapped], cfg_m.keyframe_reference_observations)
        else:
            n_ref = self._mapped_at_kf
        baseline = np.linalg.norm(tri.camera_centre(T_cw) - newest.centre) / max(self._median_depth(T_cw), 1e-9)
        return lm.need_keyframe(cfg_m, self._since_kf, n_mapped, n_ref, len(tr), baseline,
                                mapping_busy=self._since_kf <= cfg_m.keyframe_busy_frames)

    def _emit_unless_pending(self, cur: PreparedFrame) -> None:
        """Write `cur`'s row with the last tracked pose, unless its keyframe BA is pending (then the
        row is written when the BA is applied)."""
        if self._pending is None or self._pending.index != cur.index:
            self._emit(cur.index, cur.timestamp, self._T_last)

    def _keyframe(self, cur: PreparedFrame) -> None:
        """Insert a keyframe at the current frame and run local mapping (the BA synchronously, or
        handed to the worker with ``mapping.pipelined_ba``)."""
        cfg_m, tr, m = self.config.mapping, self.tracks, self.map
        self.counters["keyframes"] += 1
        self._since_kf = 0
        kf = m.add_keyframe(cur.index, cur.timestamp, self._T_last, tr.track_id, tr.uv, tr.cov, tr.info, tr.point_id)
        new = lm.triangulate_new_points(m, kf, self.K, cfg_m, self.config.initializer.chi2_2dof)
        r, _ = kf.rows_of_tracks(new.track_ids)
        tr.point_id[np.searchsorted(tr.track_id, new.track_ids)] = kf.point_id[r]
        if len(new.rejected_tracks):
            tr.keep(~np.isin(tr.track_id, new.rejected_tracks))
        if self._worker is None:
            ba = lm.local_bundle_adjustment(m, kf, self.K, cfg_m)
            # the current frame's pose is the keyframe's (refined). A track whose observation here
            # was a BA outlier keeps its point: its next keyframe row measures the point again
            self._T_last = kf.T_cw
            self._after_local_ba(kf, ba)
        else:
            problem = lm.prepare_local_ba(m, kf, self.K, cfg_m)
            if problem is None:
                self._after_local_ba(kf, None)
            else:
                self._worker.submit(problem.job)
                self.counters["ba_jobs"] += 1
                self._pending = _PendingBA(kf.id, cur.index, cur.timestamp, kf.T_cw.copy(), problem)
        self._rebase(cur)
        self._append_new_rows(kf)
        self._relocaliser.remember(kf.id, cur.image, cur.grey, tr.track_id, tr.uv_d)

    def _after_local_ba(self, kf, ba: Optional[lm.LocalBAResult]) -> int:
        """What follows keyframe `kf`'s local BA (or its absence, ba None): statistics, culling of
        redundant keyframes (``mapping.keyframe_cull_redundancy``) and of points, old keyframes
        leaving the map. Returns the number of live tracks whose point was
        culled."""
        cfg_m, tr, m = self.config.mapping, self.tracks, self.map
        if ba is not None:
            self.counters["ba_outliers"] += ba.n_outliers
            self.timings["local_ba"] += ba.time_s
        culled = lm.cull_redundant_keyframes(m, cfg_m.keyframe_cull_redundancy, cfg_m.keyframe_cull_observers)
        if culled:
            self.counters["keyframes_culled"] += len(culled)
            self._retire(culled)
        removed = m.cull_points(kf.id, cfg_m.cull_found_ratio, tr.point_id[tr.point_id >= 0])
        unmapped = np.isin(tr.point_id, removed)
        tr.point_id[unmapped] = -1
        self._retire(m.forget_old_keyframes())
        return int(unmapped.sum())

    def _take_pending(self):
        """(pending BA, the worker's result) after waiting for it; on a worker failure the keyframe
        frame's row is written with its pose-only pose and the SolverError raised."""
        p, self._pending = self._pending, None
        t0 = time.perf_counter()
        try:
            return p, self._worker.result()
        except BaseException:  # a failed worker, or Ctrl-C while waiting: the row is still written
            self._emit(p.index, p.timestamp, p.T_kf)
            raise
        finally:
            self.timings["ba_wait"] += time.perf_counter() - t0

    def _apply_pending_timed(self) -> None:
        """`_apply_pending`, its time counted as mapping."""
        t0 = time.perf_counter()
        try:
            self._apply_pending()
        finally:
            self.timings["mapping"] += time.perf_counter() - t0

    def _apply_pending(self) -> None:
        """Apply the pending local BA (by id), cull, and write the keyframe frame's row with the
        refined pose, which becomes the last tracked pose (the keyframe is still the newest tracked
        frame: this runs before the next frame's pose-only step)."""
        p, out = self._take_pending()
        kf = self.map.keyframes[p.kf_id]
        ba = lm.apply_local_ba(self.map, p.problem, out)
        # the tracked-points reference of the keyframe decision counts after culling, as when the BA
        # runs inside the keyframe step (the live tracks are still those of the keyframe)
        self._mapped_at_kf -= self._after_local_ba(kf, ba)
        self._emit(p.index, p.timestamp, kf.T_cw)
        self._T_last = kf.T_cw

    def _lost(self, cur: PreparedFrame, reason: str) -> None:
        """Tracking failed at `cur`: keep the map, start the initialisation of a possible new one
        from the last tracked frame, and try to relocalise from this frame on (with
        ``relocalisation.max_lost_frames`` 0: retire the map and initialise at once)."""
        self.counters["losses"] += 1
        if self.config.relocalisation.max_lost_frames == 0:
            log.info("frame %d: tracking lost (%s)", cur.index, reason)
            self._new_map(cur)
            return
        log.info("frame %d: tracking lost (%s); relocalising", cur.index, reason)
        self.state = LOST
        self._failed_relocalisations = 0
        self._init = None
        if self._prev is not None and self._prev.index == self._last_index:
            self._start_init(self._prev, self._anchor_at(self._last_index))
        self._relocalise(cur)

    def _relocalise(self, cur: PreparedFrame) -> None:
        """One lost frame: relocalise it in the map and resume tracking; else count the failure and
        run the new map's initialisation step (which builds it once ``max_lost_frames`` failed)."""
        if self._pending is not None:  # the BA of the last keyframe before the loss
            self._apply_pending_timed()
        t0 = time.perf_counter()
        found = self._relocaliser.relocalise(cur.image, cur.grey, self.map, self._predict(cur.index))
        self.timings["relocalise"] += time.perf_counter() - t0
        self.counters["relocalisation_attempts"] += 1
        if found is None:
            self._failed_relocalisations += 1
            self._initialise(cur)
            return
        log.info("frame %d: relocalised against keyframe %d (%d inliers) after %d failed frames", cur.index,
                 found.kf_id, len(found.point_id), self._failed_relocalisations)
        self.counters["relocalisations"] += 1
        self.relocalised_frames.append(cur.index)
        self._init = None  # the new map's initialisation is not needed
        tr = self.tracks
        tr.clear()
        tr.add(found.uv_d, found.uv, found.cov)
        tr.info, tr.point_id = found.info.copy(), found.point_id.copy()
        self.map.points.count(found.point_id, np.ones(len(found.point_id), bool))
        self._measure_stats(found.cov)
        self._set_last(cur.index, found.T_cw)
        self.state = TRACKING
        t0 = time.perf_counter()
        self._keyframe(cur)  # the relocalised frame joins the map: new tracks start here
        self.timings["mapping"] += time.perf_counter() - t0
        self._mapped_at_kf = int(tr.mapped.sum())
        self._emit_unless_pending(cur)

    def _give_up_map(self, cur: PreparedFrame) -> None:
        """The lost map leaves (a new one was initialised at `cur`): its keyframes are retired."""
        log.info("frame %d: not relocalised in %d frames; a new map replaces the lost one", cur.index,
                 self._failed_relocalisations)
        self.counters["new_maps"] += 1
        self._retire(self.map.keyframe_list())
        self._relocaliser.forget()

    def _new_map(self, cur: PreparedFrame) -> None:
        """Retire the map and initialise anew: from the last tracked frame when it is the previous
        one (then `cur` is the first frame tracked against it), else from `cur`."""
        self.counters["new_maps"] += 1
        self._retire(self.map.keyframe_list())
        self.map = Map(self.config.mapping.max_keyframes)
        self._relocaliser.forget()
        self.state = INITIALISING
        if self._prev is not None and self._prev.index == self._last_index:
            self._start_init(self._prev, self._anchor_at(self._last_index))
            self._initialise(cur)
        else:
            self._start_init(cur, self._anchor_at(cur.index))
