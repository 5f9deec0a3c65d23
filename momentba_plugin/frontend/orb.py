"""ORB baseline front-end (ORB-SLAM / pyslam style) behind the SimilarityTracker interface.

detect: OpenCV ORB (FAST + Harris ranking, 8 octaves, scale 1.2). track: the reference keypoints'
descriptors (the ones detect found, or computed at the given points, octave 0) are matched to the
current image's ORB features by Hamming distance within `search_radius` px of the prediction, with
Lowe's ratio test, a maximum distance and a mutual-best check. Covariance, as ORB-SLAM and pyslam
weight observations: sigma^2 = scale_factor^(2 * octave) px^2 * I, octave of the current keypoint.
ORB has no dense response: TrackResult.response is (N, 0, 0).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.image import to_grey_float32
from momentba_plugin.frontend.result import TrackResult

_NO_MATCH = 10_000  # Hamming distance of gated-out pairs (real ones are <= 256)


@dataclass
class OrbFeatures:
    """kps (K, 2) px, octave (K,) int, desc (K, 32) uint8."""

    kps: np.ndarray
    octave: np.ndarray
    desc: np.ndarray


class OrbFrontend:
    """ORB detection + Hamming matching; see the module docstring."""

    kind = "orb"

    def __init__(self, num_features: int = 1000, *, scale_factor: float = 1.2, n_levels: int = 8,
                 ratio: float = 0.8, max_distance: int = 64, search_radius: float = 100.0,
                 mutual: bool = True, fast_threshold: int = 20, cache_size: int = 4):
        if not 0 < ratio <= 1:
            raise ConfigError(f"OrbFrontend ratio: expected in (0, 1], got {ratio}")
        if num_features < 1 or search_radius <= 0:
            raise ConfigError(f"OrbFrontend: num_features >= 1 and search_radius > 0 expected, "
                              f"got {num_features}, {search_radius}")
        self.num_features = int(num_features)
        self.scale_factor = float(scale_factor)
        self.ratio, self.max_distance = float(ratio), int(max_distance)
        self.search_radius, self.mutual = float(search_radius), bool(mutual)
        self.orb = cv2.ORB_create(nfeatures=self.num_features, scaleFactor=self.scale_factor, nlevels=int(n_levels),
                                  fastThreshold=int(fast_threshold))
        self.cache_size = int(cache_size)
        self._cache: OrderedDict = OrderedDict()

    def features(self, image, name="image") -> OrbFeatures:
        """ORB keypoints and descriptors of `image` (cached by id, like SimilarityTracker)."""
        key = id(image)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is image:
            return hit[1]
        grey = (to_grey_float32(image, name) * 255.0 + 0.5).astype(np.uint8)
        kps, desc = self.orb.detectAndCompute(grey, None)
        feats = _to_features(kps, desc)
        feats.grey = grey
        self._cache[key] = (image, feats)
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return feats

    def detect(self, image, mask=None) -> np.ndarray:
        """ORB keypoints (K, 2) px, K <= num_features; mask: optional (H, W) bool of allowed pixels."""
        f = self.features(image)
        if mask is None or len(f.kps) == 0:
            return f.kps.copy()
        mask = np.asarray(mask, bool)
        if mask.shape != f.grey.shape:
            raise ConfigError(f"mask: expected shape {f.grey.shape} (the image's), got {mask.shape}")
        keep = mask[np.rint(f.kps[:, 1]).astype(int), np.rint(f.kps[:, 0]).astype(int)]
        return f.kps[keep]

    def _describe(self, image, kps) -> tuple:
        """(desc (N, 32) uint8, described (N,) bool) of ref keypoints: reuse detect's, else compute at octave 0."""
        f = self.features(image, "ref_image")
        desc = np.zeros((len(kps), 32), np.uint8)
        found = np.zeros(len(kps), bool)
        if len(f.kps):
            dist, idx = cKDTree(f.kps).query(kps, k=1)
            found = dist < 1e-6
            desc[found] = f.desc[idx[found]]
        missing = np.flatnonzero(~found)
        if missing.size:
            pts = cv2.KeyPoint_convert(kps[missing].astype(np.float32), 31.0)
            got, d = self.orb.compute(f.grey, pts)
            if d is not None and len(got):
                back = cKDTree(kps[missing]).query(cv2.KeyPoint_convert(got), k=1)[1]
                desc[missing[back]] = d
                found[missing[back]] = True
        return desc, found

    def track(self, ref_image, cur_image, ref_kps, predicted=None) -> TrackResult:
        kps = np.asarray(ref_kps, np.float64).reshape(-1, 2)
        if not np.isfinite(kps).all():
            raise ConfigError("ref_kps: contains NaN or infinite coordinates")
        centres = kps if predicted is None else np.asarray(predicted, np.float64).reshape(-1, 2)
        if centres.shape != kps.shape:
            raise ConfigError(f"predicted: expected shape {kps.shape}, got {centres.shape}")
        cur = self.features(cur_image, "cur_image")
        n = len(kps)
        if n == 0:
            return TrackResult.empty()
        desc, described = self._describe(ref_image, kps)
        out_kps, valid = centres.copy(), np.zeros(n, bool)
        octave, dist_best = np.zeros(n, int), np.full(n, 256)
        if len(cur.kps) >= 2 and described.any():
            D = hamming_matrix(desc, cur.desc)
            far = np.linalg.norm(centres[:, None, :] - cur.kps[None, :, :], axis=2) > self.search_radius
            D = np.where(far | ~described[:, None], _NO_MATCH, D)
            two = np.partition(D, 1, axis=1)[:, :2]
            best = D.argmin(axis=1)
            dist_best = two[:, 0]
            valid = (two[:, 0] <= self.max_distance) & (two[:, 0] < self.ratio * two[:, 1])
            if self.mutual:
                valid &= D.argmin(axis=0)[best] == np.arange(n)
            out_kps = np.where(valid[:, None], cur.kps[best], centres)
            octave = np.where(valid, cur.octave[best], 0)
        sigma2 = self.scale_factor ** (2.0 * octave)
        cov = sigma2[:, None, None] * np.eye(2)[None]
        score = (1.0 - np.minimum(dist_best, 256) / 256.0).astype(np.float32)
        return TrackResult(out_kps, valid, cov, np.zeros((n, 0, 0), np.float32), score,
                           np.rint(out_kps).astype(np.int64), np.zeros(n, np.int32), np.full(n, np.inf))


def hamming_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) int Hamming distances between binary descriptors a (N, B) and b (M, B) uint8, as one
    float32 matrix product of the unpacked bits: popcount(x xor y) = x.(1-y) + (1-x).y."""
    x = np.unpackbits(a, axis=1).astype(np.float32)
    y = np.unpackbits(b, axis=1).astype(np.float32)
    return np.rint(x @ (1.0 - y).T + (1.0 - x) @ y.T).astype(np.int64)


def _to_features(kps, desc) -> OrbFeatures:
    if not kps:
        return OrbFeatures(np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 32), np.uint8))
    pts = cv2.KeyPoint_convert(kps).astype(np.float64)
    octave = np.array([k.octave for k in kps]) & 0xFF  # OpenCV packs the octave in the low byte
    return OrbFeatures(pts, octave, desc)
