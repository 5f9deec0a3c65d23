"""What every front-end's `track` returns."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TrackResult:
    """Tracks of N reference keypoints into the current image (DESIGN.md).

    kps: (N, 2) float64 matched positions (u, v), current-image px.
    valid: (N,) bool, False for tracks rejected by forward-backward, score or border checks.
    cov: (N, 2, 2) float64 px^2 covariance of each match (eig_max * I where the map is uninformative).
    response: (N, Hs, Ws) float32 final full-resolution response maps; cell (x, y) is the image
        position origin + (x - (Ws-1)/2, y - (Hs-1)/2). (N, 0, 0) for front-ends without maps (ORB, LK).
    score: (N,) float32 match quality (peak similarity; higher is better).
    origin: (N, 2) int64 image position of each map's centre cell.
    flags: (N,) int32 covariance.CovFlag bits (0 = ordinary).
    fb_error: (N,) float64 forward-backward distance, px (inf where not computed).
    """

    kps: np.ndarray
    valid: np.ndarray
    cov: np.ndarray
    response: np.ndarray
    score: np.ndarray
    origin: np.ndarray
    flags: np.ndarray
    fb_error: np.ndarray

    def __len__(self) -> int:
        return len(self.kps)

    @classmethod
    def empty(cls, map_size: int = 0) -> "TrackResult":
        return cls(np.zeros((0, 2)), np.zeros(0, bool), np.zeros((0, 2, 2)),
                   np.zeros((0, map_size, map_size), np.float32), np.zeros(0, np.float32),
                   np.zeros((0, 2), np.int64), np.zeros(0, np.int32), np.zeros(0))
