"""OpenCV pyramidal Lucas-Kanade baseline (cv2.calcOpticalFlowPyrLK) behind the tracker interface.

detect: cv2.goodFeaturesToTrack (Shi-Tomasi). track: forward LK from the prediction, reverse LK,
valid where both converge and the forward-backward distance <= fb_threshold px. LK gives no
response map: response is (N, 0, 0) and cov the constant 1 px^2 * I.
"""
from __future__ import annotations

import cv2
import numpy as np

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.image import to_grey_float32
from momentba_plugin.frontend.result import TrackResult


class LKFrontend:
    kind = "lk"

    def __init__(self, num_features: int = 1000, *, win_size: int = 21, max_level: int = 3,
                 fb_threshold: float = 1.0, min_distance: int = 7, quality: float = 0.01):
        if win_size < 3 or max_level < 0:
            raise ConfigError(f"LKFrontend: win_size >= 3 and max_level >= 0 expected, got {win_size}, {max_level}")
        self.num_features = int(num_features)
        self.win = (int(win_size), int(win_size))
        self.max_level, self.fb_threshold = int(max_level), float(fb_threshold)
        self.min_distance, self.quality = int(min_distance), float(quality)
        self.criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)

    @staticmethod
    def _u8(image, name):
        return (to_grey_float32(image, name) * 255.0 + 0.5).astype(np.uint8)

    def detect(self, image, mask=None) -> np.ndarray:
        grey = self._u8(image, "image")
        m = None if mask is None else np.asarray(mask, np.uint8)
        pts = cv2.goodFeaturesToTrack(grey, self.num_features, self.quality, self.min_distance, mask=m)
        return np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(np.float64)

    def track(self, ref_image, cur_image, ref_kps, predicted=None) -> TrackResult:
        kps = np.asarray(ref_kps, np.float64).reshape(-1, 2)
        n = len(kps)
        if n == 0:
            return TrackResult.empty()
        if not np.isfinite(kps).all():
            raise ConfigError("ref_kps: contains NaN or infinite coordinates")
        a, b = self._u8(ref_image, "ref_image"), self._u8(cur_image, "cur_image")
        p0 = kps.astype(np.float32).reshape(-1, 1, 2)
        init = p0.copy() if predicted is None else np.asarray(predicted, np.float32).reshape(-1, 1, 2)
        lk = dict(winSize=self.win, maxLevel=self.max_level, criteria=self.criteria,
                  flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, init.copy(), **lk)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, p1.copy(), **lk)
        p1 = p1.reshape(-1, 2).astype(np.float64)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - kps, axis=1)
        H, W = b.shape
        inside = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
        valid = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb <= self.fb_threshold) & inside & np.isfinite(p1).all(1)
        p1 = np.where(np.isfinite(p1), p1, kps)
        cov = np.repeat(np.eye(2)[None], n, axis=0)
        fb = np.where(np.isfinite(fb), fb, np.inf)
        return TrackResult(p1, valid, cov, np.zeros((n, 0, 0), np.float32), (-fb).astype(np.float32),
                           np.rint(p1).astype(np.int64), np.zeros(n, np.int32), fb)
