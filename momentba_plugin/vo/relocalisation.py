"""Relocalisation after a tracking loss, as ORB-SLAM's ``Tracking::Relocalization`` (candidate
keyframes by recency instead of a bag of words): the map is kept, and a lost frame is matched
against the newest keyframes to find its pose in that map, at that map's scale.

Per candidate keyframe (newest first; only keyframes still in the map):

1. the tracker follows the keyframe's keypoints that have a map point from the keyframe's image
   into the lost frame. Search centres (distorted px), one hypothesis after the other: the map
   points projected with the pose predicted at constant velocity; the keyframe's own keypoint
   positions (the camera back where the keyframe was); and (``descriptor_matching``) each
   keypoint moved by the image motion that ORB descriptors show around it: ORB features of the
   keyframe's image matched over the whole lost frame (`OrbFrontend` without a search window:
   ratio test, mutual best), the keypoint's shift the median shift of its
   ``DESCRIPTOR_NEIGHBOURS`` nearest matched features. The tracker's coarse-to-fine pyramid
   gives each search its reach (``TrackerOptions``: about +-90 px at the defaults); the
   descriptors need no prior, for motions beyond it (long blackouts, the jump after a freeze);
2. PnP + RANSAC on (map point, undistorted match): minimal sets of 4 drawn by
   ``numpy.random.default_rng(ransac_seed)`` (fixed: the same input gives the same pose), each
   solved by ``cv2.solvePnP`` (AP3P), scored by the number of matches within
   ``ransac_threshold_px``; the iteration count adapts to the inlier ratio (``ransac_confidence``);
   the best pose is refined by least squares on its inliers (``cv2.solvePnP``, iterative);
3. with at least ``min_inliers`` PnP inliers: pose-only optimisation (`tracking.optimise_pose`,
   Huber) from the PnP pose over all matches, weighted by the tracker's covariances plus
   ``min_variance_px2`` I (a match across many frames of motion errs by more than its similarity
   response says: the patch's viewpoint changed); accepted when at least ``min_inliers`` remain.

The host records each keyframe's images and keypoints with `remember` (no tracker call, no
descriptors: tracking that never loses is unchanged) and calls `relocalise` for each lost frame.
Poses are ``T_cw``.
"""
from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
from scipy.spatial import cKDTree

from momentba_plugin.frontend.orb import OrbFrontend
from momentba_plugin.vo import triangulation as tri
from momentba_plugin.vo.config import RelocalisationConfig, TrackingConfig
from momentba_plugin.vo.measurements import floored_information
from momentba_plugin.vo.tracking import optimise_pose, search_centres, track_into

log = logging.getLogger(__name__)

#: points of one PnP minimal set (AP3P: three for the solutions, one to choose among them)
MINIMAL_SET = 4
#: ORB search window (px) wide enough for the whole image: descriptor matching without a prior
_WHOLE_IMAGE_PX = 1e6
#: ORB's patch side (px): smaller images hold no describable keypoint
ORB_PATCH_PX = 31
#: matched ORB features whose median shift moves a keyframe keypoint (descriptor hypothesis)
DESCRIPTOR_NEIGHBOURS = 8


@dataclass
class KeyframeView:
    """What relocalisation needs of a keyframe: its id, the image the tracker takes (array or a
    prepared handle), the uint8 grey image (H, W), and its tracks' ids and distorted positions
    (px) in that image."""

    kf_id: int
    image: object
    grey: np.ndarray
    track_id: np.ndarray
    uv_d: np.ndarray


@dataclass
class Relocalised:
    """A relocalised frame: ``T_cw`` (4, 4), the keyframe it was matched against, and per pose inlier
    its map point id (K,), distorted / undistorted px (K, 2), covariance / information (K, 2, 2)
    in undistorted px² / px^-2."""

    T_cw: np.ndarray
    kf_id: int
    point_id: np.ndarray
    uv_d: np.ndarray
    uv: np.ndarray
    cov: np.ndarray
    info: np.ndarray


def pnp_ransac(xyz: np.ndarray, uv: np.ndarray, K, cfg: RelocalisationConfig):
    """(T_cw (4, 4), inliers (N,)) of world points `xyz` (N, 3) seen at undistorted pixels `uv`
    (N, 2) with intrinsics K = (fx, fy, cx, cy), by RANSAC over AP3P minimal sets (module
    docstring); (None, all False) when no hypothesis explains a minimal set."""
    n = len(xyz)
    best_T, best = None, np.zeros(n, bool)
    if n < MINIMAL_SET:
        return best_T, best
    fx, fy, cx, cy = K
    Km = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(cfg.ransac_seed)
    thr2 = cfg.ransac_threshold_px ** 2

    def pose_and_inliers(rvec, tvec):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        Xc = tri.camera_points(T, xyz)
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = np.column_stack([fx * Xc[:, 0] / z + cx, fy * Xc[:, 1] / z + cy])
            return T, (z > 0) & (((proj - uv) ** 2).sum(1) <= thr2)

    needed, it, best_rt = cfg.ransac_iterations, 0, None
    while it < min(needed, cfg.ransac_iterations):
        it += 1
        pick = rng.choice(n, MINIMAL_SET, replace=False)
        try:
            ok, rvec, tvec = cv2.solvePnP(xyz[pick], uv[pick], Km, None, flags=cv2.SOLVEPNP_AP3P)
        except cv2.error:  # a degenerate (collinear, coincident) minimal set
            continue
        if not ok or not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            continue
        T, inl = pose_and_inliers(rvec, tvec)
        if inl.sum() > best.sum():
            best_T, best, best_rt = T, inl, (rvec, tvec)
            miss = 1.0 - (best.sum() / n) ** MINIMAL_SET  # chance that a minimal set holds an outlier
            if miss <= 0:
                break
            if miss < 1:
                needed = int(np.ceil(np.log(1 - cfg.ransac_confidence) / np.log(miss)))
    if best.sum() >= MINIMAL_SET + 2:  # least squares on the inliers (the minimal set's pose is rough)
        ok, rvec, tvec = cv2.solvePnP(xyz[best], uv[best], Km, None, best_rt[0].copy(), best_rt[1].copy(),
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if ok and np.isfinite(rvec).all() and np.isfinite(tvec).all():
            T, inl = pose_and_inliers(rvec, tvec)
            if inl.sum() >= best.sum():
                best_T, best = T, inl
    return best_T, best


class Relocaliser:
    """Relocalisation against the newest keyframes (module docstring). ``tracker``, ``camera`` and
    ``calibration`` are the host's (what `tracking.track_into` takes); ``tracking`` its
    TrackingConfig (pose-only schedule, Huber threshold, image border)."""

    def __init__(self, cfg: RelocalisationConfig, tracking: TrackingConfig, tracker, camera, calibration=None):
        self.cfg = cfg
        self.tracking = tracking
        self.tracker = tracker
        self.camera = camera
        self.calibration = calibration
        self.K = camera.params
        self._views: deque = deque(maxlen=cfg.keyframes)
        self._orb = OrbFrontend(cfg.orb_features, search_radius=_WHOLE_IMAGE_PX) if cfg.descriptor_matching else None

    def remember(self, kf_id: int, image, grey: np.ndarray, track_id: np.ndarray, uv_d: np.ndarray) -> None:
        """Keep keyframe `kf_id`'s images (the tracker's, uint8 grey) and its tracks (ids (N,),
        distorted px (N, 2)) as a candidate; the oldest of more than ``keyframes`` is forgotten."""
        self._views.append(KeyframeView(kf_id, image, grey, np.array(track_id, np.int64),
                                        np.array(uv_d, np.float64)))

    def forget(self) -> None:
        """Drop every candidate (the map they belong to was given up)."""
        self._views.clear()

    def relocalise(self, image, grey: np.ndarray, the_map, T_pred: Optional[np.ndarray]) -> Optional[Relocalised]:
        """The pose of the frame (`image` as the tracker takes it, `grey` uint8 (H, W)) in
        `the_map` (a `vo.map.Map`), or None. ``T_pred``: the constant-velocity prediction (T_cw)
        for this frame, the first pose hypothesis (None: leave it out)."""
        for view in reversed(self._views):
            kf = the_map.keyframes.get(view.kf_id)
            if kf is None:
                continue
            rows, found = kf.rows_of_tracks(view.track_id)
            pid = np.where(found, kf.point_id[rows], -1)
            idx, has = the_map.points.index(pid)
            has &= pid >= 0
            if has.sum() < self.cfg.min_inliers:
                continue
            xyz, uv_ref = the_map.points.xyz[idx[has]], view.uv_d[has]
            poses = [kf.T_cw] if T_pred is None else [T_pred, kf.T_cw]
            hypotheses = [lambda T=T: search_centres(self.camera, T, T, uv_ref, uv_ref, xyz, np.ones(len(xyz), bool),
                                                     1.0) for T in poses]
            if self._orb is not None and min(grey.shape[:2]) > ORB_PATCH_PX:
                hypotheses.append(lambda: self._descriptor_centres(view.grey, grey, uv_ref))
            for centres_of in hypotheses:
                centres = centres_of()
                if centres is None:
                    continue
                found_pose = self._match(view, image, uv_ref, centres, xyz, pid[has])
                if found_pose is not None:
                    return found_pose
        return None

    def _descriptor_centres(self, kf_grey: np.ndarray, grey: np.ndarray, uv_ref: np.ndarray) -> Optional[np.ndarray]:
        """Search centres (K, 2) px for the keyframe keypoints `uv_ref` (K, 2) from ORB matches
        between the keyframe's grey image and the frame's (module docstring, step 1); None with
        fewer than ``DESCRIPTOR_NEIGHBOURS`` matches."""
        kps = self._orb.detect(kf_grey)
        res = self._orb.track(kf_grey, grey, kps)
        ok = np.asarray(res.valid, bool)
        log.debug("relocalisation: %d of %d ORB features matched", int(ok.sum()), len(kps))
        if ok.sum() < DESCRIPTOR_NEIGHBOURS:
            return None
        src, shift = kps[ok], np.asarray(res.kps, np.float64)[ok] - kps[ok]
        _, near = cKDTree(src).query(uv_ref, k=DESCRIPTOR_NEIGHBOURS)
        return uv_ref + np.median(shift[near], axis=1)

    def _match(self, view: KeyframeView, image, uv_ref, centres, xyz, point_id) -> Optional[Relocalised]:
        """Steps 1-3 of the module docstring for one keyframe and one set of search centres."""
        cfg, cfg_t = self.cfg, self.tracking
        tf = track_into(self.tracker, view.image, image, uv_ref, centres, self.camera, cfg_t.border_px,
                        self.calibration)
        ok = tf.ok
        if ok.sum() < cfg.min_inliers:
            return None
        T0, pnp_inl = pnp_ransac(xyz[ok], tf.uv[ok], self.K, cfg)
        if T0 is None or pnp_inl.sum() < cfg.min_inliers:
            return None
        info = floored_information(tf.cov[ok], cfg.min_variance_px2)
        T, inl = optimise_pose(T0, xyz[ok], tf.uv[ok], info, self.K, huber=cfg_t.huber,
                               rounds=cfg_t.pose_rounds, iterations=cfg_t.pose_iterations)
        log.debug("relocalisation against keyframe %d: %d matches, %d PnP inliers, %d pose inliers",
                  view.kf_id, int(ok.sum()), int(pnp_inl.sum()), int(inl.sum()))
        if inl.sum() < cfg.min_inliers:
            return None
        rows = np.flatnonzero(ok)[inl]
        return Relocalised(T, view.kf_id, point_id[rows], tf.uv_d[rows], tf.uv[rows], tf.cov[rows], tf.info[rows])
