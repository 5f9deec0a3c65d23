"""The live feature tracks: one row per feature followed from frame to frame.

``track_id`` (increasing, so rows stay sorted), ``ref_uv_d`` the position in the reference image
(the newest keyframe, or the initialisation's reference frame) in DISTORTED pixels, used when the
tracker matches against that image (``tracking.match_against: keyframe``);
``uv_d`` the position in the last frame (distorted px), ``uv`` the same point in undistorted pixels,
``cov`` / ``info`` its covariance / information in undistorted px² / px^-2 (from the last match),
and ``point_id`` the map point it measures (-1 for a candidate track without one yet).
"""
from __future__ import annotations

import numpy as np

_FIELDS = ("track_id", "ref_uv_d", "uv_d", "uv", "cov", "info", "point_id")


class Tracks:
    def __init__(self):
        self.track_id = np.zeros(0, np.int64)
        self.ref_uv_d = np.zeros((0, 2))
        self.uv_d = np.zeros((0, 2))
        self.uv = np.zeros((0, 2))
        self.cov = np.zeros((0, 2, 2))
        self.info = np.zeros((0, 2, 2))
        self.point_id = np.zeros(0, np.int64)
        self._next = 0

    def __len__(self) -> int:
        return len(self.track_id)

    @property
    def mapped(self) -> np.ndarray:
        return self.point_id >= 0

    def add(self, uv_d: np.ndarray, uv: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """Start tracks at distorted pixels uv_d (K, 2) (undistorted uv, covariance cov); returns their ids."""
        k = len(uv_d)
        ids = np.arange(self._next, self._next + k, dtype=np.int64)
        self._next += k
        self.track_id = np.concatenate([self.track_id, ids])
        self.ref_uv_d = np.concatenate([self.ref_uv_d, uv_d])
        self.uv_d = np.concatenate([self.uv_d, uv_d])
        self.uv = np.concatenate([self.uv, uv])
        self.cov = np.concatenate([self.cov, cov])
        self.info = np.concatenate([self.info, np.linalg.inv(cov) if k else cov])
        self.point_id = np.concatenate([self.point_id, np.full(k, -1, np.int64)])
        return ids

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the rows where `mask` is True (order preserved)."""
        for name in _FIELDS:
            setattr(self, name, getattr(self, name)[mask])

    def update(self, uv_d, uv, cov, info) -> None:
        """New positions and covariances for every row (after tracking into a new frame)."""
        self.uv_d, self.uv, self.cov, self.info = uv_d, uv, cov, info

    def rebase(self) -> None:
        """The last frame becomes the reference image: reference positions = current positions."""
        self.ref_uv_d = self.uv_d.copy()

    def clear(self) -> None:
        self.keep(np.zeros(len(self), bool))
