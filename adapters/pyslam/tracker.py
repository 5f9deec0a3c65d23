"""A pyslam ``FeatureTracker`` backed by MomentBA's `SimilarityTracker`.

Interface read at luigifreda/pyslam commit e7a0628acc71469a950096fa267d9bf76d22a04f
(``pyslam/local_features/feature_tracker.py``, ``feature_matcher.py``,
``pyslam/slam/feature_tracker_shared.py``): the tracker exposes ``feature_manager`` (pyramid
arrays, descriptor norm and distances), ``matcher`` (``match(...)`` returning ``idxs1, idxs2``),
``detectAndCompute(frame, mask=None) -> (list of cv2.KeyPoint, descriptors)`` and
``track(image_ref, image_cur, kps_ref, des_ref) -> result with kps_ref, kps_cur, des_ref, des_cur,
idxs_ref, idxs_cur, kps_ref_matched, kps_cur_matched``.

What each keypoint carries:

- ``octave`` = 0: SimilarityTracker detects at full resolution. The pyramid arrays follow
  ``num_levels`` / ``scale_factor`` / ``sigma_level0`` as pyslam builds them, so ``octave`` is a
  valid index into ``scale_factors``, ``level_sigmas2`` and ``inv_level_sigmas2``; the default is
  one level (like pyslam's SuperPoint and XFeat configs).
- ``class_id`` = row of the (N, 2, 2) covariance array (px^2, distorted image) recorded for that
  image (`attach.Detection`); `install` copies it onto the pyslam Frame as ``kps_cov`` /
  ``kps_info`` in undistorted pixels.
- a descriptor (float32, unit length, compared with L2): the learned descriptor sampled at the
  keypoint (kind "learned") or the zero-mean unit-norm grey patch (kind "ncc"; its L2 distance is
  sqrt(2 - 2 NCC)). pyslam's SLAM path matches frames by descriptors and projection search; the
  descriptors make that path work with our keypoints.

Covariance at detection (SLAM path): each keypoint's moment covariance of its own similarity
response, the keypoint's patch searched around itself in its own image (``track(img, img, kps)``):
how well the image content pins that point down, in each direction (an edge point is long along
the edge). In ``track`` (pyslam's visual-odometry path) the covariance of the actual match is
returned as ``cov_cur``.
"""
from __future__ import annotations

import dataclasses
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from adapters.pyslam.attach import Detection
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.tracker import SimilarityTracker

TRACKER_TYPE = "MOMENTBA"  #: tracker_type / detector_type / descriptor_type name of this tracker
DETECTIONS_KEPT = 8  #: recorded detections (images) kept for `detection_for`


class FeatureManager:
    """pyslam's feature-manager attributes for the MomentBA tracker (single-scale detection).

    Pyramid: ``scale_factors[l] = scale_factor**l``, ``level_sigmas2[l] = (sigma_level0 *
    scale_factors[l])**2`` px^2, ``inv_level_sigmas2 = 1 / level_sigmas2``, l < num_levels.
    Descriptors: float32 unit vectors, ``norm_type = cv2.NORM_L2``; distances in [0, 2].
    """

    def __init__(self, tracker: "MomentBAFeatureTracker", num_levels: int, scale_factor: float,
                 sigma_level0: float, max_descriptor_distance: float):
        if int(num_levels) < 1 or scale_factor < 1.0 or sigma_level0 <= 0:
            raise ConfigError(f"MomentBA tracker: num_levels >= 1, scale_factor >= 1 and sigma_level0 > 0 expected, "
                              f"got {num_levels}, {scale_factor}, {sigma_level0}")
        self._tracker = tracker
        self.num_levels = int(num_levels)
        self.scale_factor = float(scale_factor)
        self.inv_scale_factor = 1.0 / self.scale_factor
        self.log_scale_factor = float(np.log(self.scale_factor))
        self.scale_factors = self.scale_factor ** np.arange(self.num_levels, dtype=np.float64)
        self.inv_scale_factors = 1.0 / self.scale_factors
        self.level_sigmas = float(sigma_level0) * self.scale_factors
        self.level_sigmas2 = self.level_sigmas ** 2
        self.inv_level_sigmas2 = 1.0 / self.level_sigmas2
        self.norm_type = cv2.NORM_L2
        self.detector_type = self.descriptor_type = TRACKER_TYPE
        self.oriented_features = False
        self.max_descriptor_distance = float(max_descriptor_distance)
        self._normal_num_features = tracker.similarity.detector_options.num_features

    @property
    def num_features(self) -> int:
        return self._tracker.similarity.detector_options.num_features

    def set_double_num_features(self):
        self._set_num_features(2 * self._normal_num_features)

    def set_normal_num_features(self):
        self._set_num_features(self._normal_num_features)

    def _set_num_features(self, n: int):
        s = self._tracker.similarity
        s.detector_options = dataclasses.replace(s.detector_options, num_features=int(n))

    @staticmethod
    def descriptor_distance(d1, d2) -> float:
        """L2 distance of two descriptors."""
        return float(np.linalg.norm(np.asarray(d1, np.float32).ravel() - np.asarray(d2, np.float32).ravel()))

    @staticmethod
    def descriptor_distances(des1, des2) -> np.ndarray:
        """Row-wise L2 distances of (N, D) descriptors (or one (D,) against N)."""
        a, b = np.atleast_2d(np.asarray(des1, np.float32)), np.atleast_2d(np.asarray(des2, np.float32))
        return np.linalg.norm(a - b, axis=1)


@dataclass
class MatchResult:
    """pyslam's FeatureMatchingResult fields used by the SLAM path."""

    idxs1: np.ndarray
    idxs2: np.ndarray
    des1: np.ndarray | None = None
    des2: np.ndarray | None = None
    kps1: object = None
    kps2: object = None


class DescriptorMatcher:
    """Brute-force L2 matching of unit descriptors with Lowe's ratio test and one-to-one matches
    (each des2 row keeps its best des1 match); pyslam's ``FeatureMatcher.match`` contract."""

    def __init__(self, ratio_test: float):
        if not 0 < ratio_test <= 1:
            raise ConfigError(f"MomentBA tracker match_ratio_test: expected in (0, 1], got {ratio_test}")
        self.ratio_test = float(ratio_test)
        self.norm_type = cv2.NORM_L2
        self.matcher_type = TRACKER_TYPE
        self.detector_type = self.descriptor_type = TRACKER_TYPE
        self.cross_check = False

    def match(self, img1, img2, des1, des2, kps1=None, kps2=None, ratio_test=None, row_matching=False,
              max_disparity=None, data=None) -> MatchResult:
        if row_matching:
            raise ConfigError("MomentBA matcher: row (stereo) matching is not supported; use sensor_type: mono")
        ratio = self.ratio_test if ratio_test is None else float(ratio_test)
        a = np.asarray(des1, np.float32).reshape(len(des1), -1)
        b = np.asarray(des2, np.float32).reshape(len(des2), -1)
        empty = np.zeros(0, dtype=np.int64)
        if len(a) == 0 or len(b) < 2:
            return MatchResult(empty, empty, des1, des2, kps1, kps2)
        d2 = np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * a @ b.T, 0.0)
        best2 = np.argpartition(d2, 1, axis=1)[:, :2]
        d_best = np.take_along_axis(d2, best2, 1)
        order = np.argsort(d_best, axis=1)
        j = np.take_along_axis(best2, order[:, :1], 1)[:, 0]
        d_first, d_second = np.sort(d_best, axis=1).T
        passed = np.sqrt(d_first) < ratio * np.sqrt(d_second)
        i = np.flatnonzero(passed)
        j, d = j[passed], d_first[passed]
        keep = np.lexsort((d, j))  # per train index, the smallest distance first
        first = np.ones(len(keep), dtype=bool)
        first[1:] = j[keep][1:] != j[keep][:-1]
        sel = np.sort(keep[first])
        return MatchResult(i[sel].astype(np.int64), j[sel].astype(np.int64), des1, des2, kps1, kps2)


@dataclass
class TrackingResult:
    """pyslam's FeatureTrackingResult fields (arrays float32 (N, 2) px, index arrays int64) plus
    ``cov_cur`` (n, 2, 2) float64 px^2: covariance of each matched current keypoint (distorted image)."""

    kps_ref: np.ndarray
    kps_cur: np.ndarray
    des_ref: np.ndarray | None
    des_cur: np.ndarray | None
    idxs_ref: np.ndarray
    idxs_cur: np.ndarray
    kps_ref_matched: np.ndarray
    kps_cur_matched: np.ndarray
    cov_cur: np.ndarray


class MomentBAFeatureTracker:
    """pyslam FeatureTracker over `SimilarityTracker`; see the module docstring.

    kind: "ncc" | "learned"; covariance: "anisotropic" | "isotropic" | "constant" | "structure";
    tracker_options: `TrackerOptions` fields (search_radius, tau, ...).
    """

    def __init__(self, num_features: int = 1000, kind: str = "ncc", covariance: str = "anisotropic",
                 num_levels: int = 1, scale_factor: float = 1.2, sigma_level0: float = 1.0,
                 match_ratio_test: float = 0.8, max_descriptor_distance: float = 1.0, tracker_options=None):
        self.similarity = SimilarityTracker(kind=kind, num_features=int(num_features), covariance=covariance,
                                            **(tracker_options or {}))
        self.kind = kind
        self.tracker_type = self.detector_type = self.descriptor_type = TRACKER_TYPE
        self.feature_manager = FeatureManager(self, num_levels, scale_factor, sigma_level0, max_descriptor_distance)
        self.matcher = DescriptorMatcher(match_ratio_test)
        self.matcher_type = self.matcher.matcher_type
        self.keypoint_size = float(2 * self.similarity.options.patch_radius + 1)
        self._detections: OrderedDict = OrderedDict()

    # --- pyslam FeatureTracker properties -------------------------------------------------------
    num_features = property(lambda self: self.feature_manager.num_features)
    num_levels = property(lambda self: self.feature_manager.num_levels)
    scale_factor = property(lambda self: self.feature_manager.scale_factor)
    norm_type = property(lambda self: self.feature_manager.norm_type)
    descriptor_distance = property(lambda self: self.feature_manager.descriptor_distance)
    descriptor_distances = property(lambda self: self.feature_manager.descriptor_distances)

    def set_double_num_features(self):
        self.feature_manager.set_double_num_features()

    def set_normal_num_features(self):
        self.feature_manager.set_normal_num_features()

    # --- detection ------------------------------------------------------------------------------
    def detectAndCompute(self, frame, mask=None):
        """Keypoints of image ``frame`` (list of cv2.KeyPoint, octave 0, class_id = covariance row)
        and descriptors (N, D) float32 unit rows; the covariances are recorded (`detection_for`)."""
        image = frame
        if mask is not None:
            mask = np.asarray(mask) > 0
        kps = self.similarity.detect(image, mask)
        cov = np.zeros((0, 2, 2))
        score = np.zeros(0, np.float32)
        if len(kps):
            res = self.similarity.track(image, image, kps)
            cov, score = res.cov, res.score
            cov = np.where(np.isfinite(cov).all(axis=(1, 2))[:, None, None], cov, np.nan)
        keypoints = [cv2.KeyPoint(float(u), float(v), self.keypoint_size, -1.0, float(s), 0, int(i))
                     for i, (u, v, s) in enumerate(zip(kps[:, 0], kps[:, 1], score))]
        self._record(image, Detection(keypoints, cov))
        return keypoints, self.descriptors(image, kps)

    def descriptors(self, image, kps) -> np.ndarray:
        """(N, D) float32 unit-length descriptors at keypoints (N, 2) px of ``image``."""
        prep = self.similarity.prepare(image)
        kps = np.asarray(kps, dtype=np.float64).reshape(-1, 2)
        if self.kind == "learned":
            from momentba_plugin.frontend.correlation import sample_descriptors
            from momentba_plugin.frontend.network import STRIDE

            level = prep.features[0]
            return np.ascontiguousarray(sample_descriptors(level.desc, kps, STRIDE, level.map_shape), np.float32)
        from momentba_plugin.frontend.ncc_response import sample_patches

        patches, _ = sample_patches(torch.from_numpy(np.ascontiguousarray(prep.grey)), kps,
                                    self.similarity.options.patch_radius)
        flat = patches.reshape(len(kps), -1).double().numpy()
        flat = flat - flat.mean(1, keepdims=True)
        return (flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-12)).astype(np.float32)

    def _record(self, image, detection: Detection) -> None:
        self._detections[id(image)] = (image, detection)
        self._detections.move_to_end(id(image))
        while len(self._detections) > DETECTIONS_KEPT:
            self._detections.popitem(last=False)

    def detection_for(self, image) -> Detection | None:
        """The recorded detection of this very image object (None if not among the last few)."""
        hit = self._detections.get(id(image))
        return hit[1] if hit is not None and hit[0] is image else None

    # --- tracking (pyslam's visual-odometry path) -----------------------------------------------
    def track(self, image_ref, image_cur, kps_ref, des_ref=None) -> TrackingResult:
        """Track reference keypoints (N, 2) px into ``image_cur``; like pyslam's LK tracker the
        result keeps only the tracked ones (kps_ref = kps_ref_matched, kps_cur = kps_cur_matched)."""
        kps_ref = np.asarray(kps_ref, dtype=np.float64).reshape(-1, 2)
        res = self.similarity.track(image_ref, image_cur, kps_ref)
        idxs = np.flatnonzero(res.valid).astype(np.int64)
        ref = kps_ref[idxs].astype(np.float32)
        cur = res.kps[idxs].astype(np.float32)
        return TrackingResult(kps_ref=ref, kps_cur=cur, des_ref=None, des_cur=None, idxs_ref=idxs,
                              idxs_cur=np.arange(len(idxs), dtype=np.int64), kps_ref_matched=ref,
                              kps_cur_matched=cur, cov_cur=res.cov[idxs])
