"""A pyslam ``FeatureTracker`` backed by MomentBA's `SimilarityTracker`.

Interface read at luigifreda/pyslam commits e7a0628acc71469a950096fa267d9bf76d22a04f and
8a7b88b9e6be3f823d4330122ab6c7b3dcc89b8c (``pyslam/local_features/feature_tracker.py``,
``feature_matcher.py``, ``pyslam/slam/feature_tracker_shared.py``, ``tracking.py``,
``visual_odometry.py``): the tracker exposes ``feature_manager`` (pyramid arrays, descriptor norm
and distances), ``matcher`` (``match(...)`` returning ``idxs1, idxs2``), ``tracker_type`` /
``matcher_type`` / ``detector_type`` / ``descriptor_type`` as enum members (pyslam prints their
``.name``), ``detectAndCompute(frame, mask=None) -> (list of cv2.KeyPoint, descriptors)`` and
``track(image_ref, image_cur, kps_ref, des_ref, mask_ref=None, mask_cur=None) -> result with
kps_ref, kps_cur, des_ref, des_cur, idxs_ref, idxs_cur, kps_ref_matched, kps_cur_matched``
(8a7b88b added the masks; e7a0628 calls it without them).

What each keypoint carries:

- position: SimilarityTracker's detection moved to the strongest full-resolution Shi-Tomasi
  response within +-1 px (`keypoints.snap_to_texture_peaks`; the learned detector scores a stride-2
  grid, whose +-1 px quantisation cost pyslam's 0.28 px initializer test most of its inliers).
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
returned as ``cov_cur``, and the current keypoints are topped up with new detections away from the
tracks whenever fewer than ``num_features`` were tracked: pyslam's ``main_vo.py`` re-detects only
for its own LK tracker and otherwise tracks exactly the ``kps_cur`` it is given back.
"""
from __future__ import annotations

import dataclasses
import enum
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from adapters.pyslam.attach import Detection
from adapters.pyslam.checks import descriptor_array, image_shape, keypoint_array, mask_array
from adapters.pyslam.keypoints import free_of, snap_to_texture_peaks
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.detector import shi_tomasi_score
from momentba_plugin.frontend.tracker import SimilarityTracker


class MomentBAType(str, enum.Enum):
    """The tracker / matcher / detector / descriptor type of this tracker. An enum member, as
    pyslam's own types are (``tracking.py`` and ``visual_odometry.py`` print ``matcher_type.name``
    and ``tracker_type.name``), and a ``str`` equal to ``"MOMENTBA"`` (what configs write)."""

    MOMENTBA = "MOMENTBA"


TRACKER_TYPE = MomentBAType.MOMENTBA  #: tracker_type / matcher_type / detector_type / descriptor_type
DETECTIONS_KEPT = 8  #: recorded detections (images) kept for `detection_for`
SNAP_RADIUS = 1  #: px: detections move to the strongest full-resolution Shi-Tomasi response this close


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
        if not 0 < ratio <= 1:
            raise ConfigError(f"MomentBA matcher ratio_test: expected in (0, 1], got {ratio_test}")
        a = descriptor_array(des1, "MomentBA matcher des1")
        b = descriptor_array(des2, "MomentBA matcher des2")
        empty = np.zeros(0, dtype=np.int64)
        if len(a) == 0 or len(b) < 2:
            return MatchResult(empty, empty, des1, des2, kps1, kps2)
        if a.shape[1] != b.shape[1]:
            raise ConfigError(f"MomentBA matcher: des1 has {a.shape[1]} columns and des2 {b.shape[1]}; descriptors "
                              "of one tracker kind (ncc or learned) expected on both sides")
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
        and descriptors (N, D) float32 unit rows; the covariances are recorded (`detection_for`).
        mask: optional (H, W), non-zero where keypoints are allowed."""
        image = frame
        shape = image_shape(image, "MomentBA detectAndCompute image")
        kps = self._detect(image, mask_array(mask, shape, "MomentBA detectAndCompute mask"))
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

    def _detect(self, image, mask, limit=None) -> np.ndarray:
        """SimilarityTracker's keypoints (N, 2) px, snapped to full-resolution texture peaks (see the
        module docstring), at most ``limit`` (None: num_features), without duplicates."""
        kps = self.similarity.detect(image, mask)
        if len(kps):
            texture = shi_tomasi_score(self.similarity.prepare(image).grey)
            if mask is not None:
                texture = np.where(mask, texture, -np.inf)
            kps = snap_to_texture_peaks(texture, kps, SNAP_RADIUS)
            _, first = np.unique(kps, axis=0, return_index=True)
            kps = kps[np.sort(first)]
        return kps if limit is None else kps[:limit]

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
    def track(self, image_ref, image_cur, kps_ref, des_ref=None, mask_ref=None, mask_cur=None) -> TrackingResult:
        """Track reference keypoints (N, 2) px into ``image_cur`` (pyslam's ``FeatureTracker.track``).

        kps_ref / idxs_ref: all reference keypoints and the tracked ones; kps_cur: the tracked
        positions (``kps_cur[:n]``, ``idxs_cur = arange(n)``) followed, when fewer than
        ``num_features`` were tracked, by new detections in ``image_cur`` farther than a patch
        (``keypoint_size`` px) from every track, so that a caller that tracks ``kps_cur`` next (pyslam's
        ``main_vo.py``) keeps ``num_features`` points. mask_ref: reference keypoints outside it are
        not tracked; mask_cur: tracks ending outside it are dropped and new points are detected only
        inside it (both (H, W), non-zero = allowed, or None). des_cur: descriptors of kps_cur.
        """
        shape_ref = image_shape(image_ref, "MomentBA track image_ref")
        shape_cur = image_shape(image_cur, "MomentBA track image_cur")
        if shape_ref != shape_cur:
            raise ConfigError(f"MomentBA track: image_ref is {shape_ref} and image_cur {shape_cur}; one camera expected")
        kps_ref = keypoint_array(kps_ref, "MomentBA track kps_ref")
        m_ref = mask_array(mask_ref, shape_ref, "MomentBA track mask_ref")
        m_cur = mask_array(mask_cur, shape_cur, "MomentBA track mask_cur")
        candidates = np.arange(len(kps_ref))
        if m_ref is not None and len(kps_ref):
            uv = np.clip(np.rint(kps_ref), 0, [shape_ref[1] - 1, shape_ref[0] - 1]).astype(int)
            candidates = candidates[m_ref[uv[:, 1], uv[:, 0]]]
        tracked = np.zeros((0, 2))
        cov = np.zeros((0, 2, 2))
        idxs = np.zeros(0, dtype=np.int64)
        if len(candidates):
            res = self.similarity.track(image_ref, image_cur, kps_ref[candidates])
            ok = res.valid.copy()
            if m_cur is not None:
                uv = np.clip(np.rint(res.kps), 0, [shape_cur[1] - 1, shape_cur[0] - 1]).astype(int)
                ok &= m_cur[uv[:, 1], uv[:, 0]]
            idxs, tracked, cov = candidates[ok].astype(np.int64), res.kps[ok], res.cov[ok]
        kps_cur = tracked
        missing = self.num_features - len(tracked)
        if missing > 0:
            new = self._detect(image_cur, free_of(shape_cur, tracked, self.keypoint_size, m_cur), limit=missing)
            kps_cur = np.concatenate([tracked, new.reshape(-1, 2)])
        kps_cur = kps_cur.astype(np.float32)
        ref = kps_ref.astype(np.float32)
        return TrackingResult(kps_ref=ref, kps_cur=kps_cur, des_ref=des_ref,
                              des_cur=self.descriptors(image_cur, kps_cur), idxs_ref=idxs,
                              idxs_cur=np.arange(len(idxs), dtype=np.int64), kps_ref_matched=ref[idxs],
                              kps_cur_matched=kps_cur[: len(idxs)], cov_cur=cov)
