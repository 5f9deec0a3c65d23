"""A geometric simulation for exercising the VO host without images: world points on the walls of
a room, the synthetic renderer's camera trajectories, and an oracle tracker that returns each
point's true projection plus Gaussian noise drawn from a known per-point 2x2 covariance.

The host's own logic (initialisation, keyframes, triangulation, local BA, recovery, memory bound)
can then be measured against exact ground truth, fast, and with covariances that are right by
construction. `geometric_sequence` returns an io `Sequence` whose "images" are tiny placeholders
(the oracle identifies frames by the placeholder's index); the oracle needs the same object.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from momentba_plugin.geometry.camera import PinholeCamera
from momentba_plugin.geometry.lie import se3_inverse
from momentba_plugin.io.base import Frame, Sequence
from momentba_plugin.synth.trajectories import FPS, Trajectory
from momentba_plugin.synth.world import CameraSpace
from momentba_plugin.vo import triangulation as tri


@dataclass
class OracleResult:
    """The fields of a front-end's TrackResult that the host uses."""

    kps: np.ndarray
    valid: np.ndarray
    cov: np.ndarray


def room_points(n: int, rng, lo=(-1.0, -1.0, 0.0), hi=(8.0, 6.0, 3.0)) -> np.ndarray:
    """(n, 3) points uniformly on the six faces of the box lo..hi (world metres)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    P = rng.uniform(lo, hi, (n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    P[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return P


def point_covariances(n: int, rng, eig_small=0.05, eig_large=1.0) -> np.ndarray:
    """(n, 2, 2) covariances (px²) with eigenvalues spread over [eig_small, eig_large] and random
    orientation: the mix of corners and edges a real tracker reports."""
    a = rng.uniform(0, np.pi, n)
    l1 = rng.uniform(eig_small, eig_large, n)
    l2 = np.where(rng.random(n) < 0.5, l1, rng.uniform(eig_small, eig_large, n))
    c, s = np.cos(a), np.sin(a)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], 1)
    return R @ (np.stack([l1, l2], -1)[:, :, None] * np.eye(2)) @ R.transpose(0, 2, 1)


class GeometricWorld:
    """Points, per-point covariances, camera and ground-truth poses ``T_wc`` (N, 4, 4)."""

    def __init__(self, frames: int, seed: int = 0, n_points: int = 4000, motion: str = "handheld", camera=None,
                 eig_small: float = 0.05, eig_large: float = 1.0):
        rng = np.random.default_rng(seed)
        self.camera = camera or PinholeCamera(320.0, 320.0, 319.5, 239.5, 640, 480)
        self.points = room_points(n_points, rng)
        self.cov = point_covariances(n_points, rng, eig_small, eig_large)
        self._chol = np.linalg.cholesky(self.cov)
        space = CameraSpace(np.array([2.0, 1.5, 1.2]), np.array([5.0, 3.5, 1.8]), 0.0, 1.0, 0.1)
        self.timestamps = np.arange(frames) / FPS[motion]
        self.T_wc = Trajectory(space, motion, seed, max(self.timestamps[-1], 1e-3)).pose(self.timestamps)
        self.rng = np.random.default_rng(seed + 1)
        self.blank = set()

    def visible(self, i: int):
        """(point indices, distorted pixels) of the points visible in frame i."""
        Xc = tri.camera_points(se3_inverse(self.T_wc[i]), self.points)
        uv, ok = self.camera.project(Xc, min_depth=0.1)
        ok &= self.camera.in_image(uv, 10)
        return np.flatnonzero(ok), uv[ok]


class OracleTracker:
    """detect/track on `geometric_sequence` placeholders. ``covariance``: 'anisotropic' reports each
    point's true covariance, 'isotropic' its trace / 2 * I, 'constant' 1 px² * I (the noise drawn is
    always the true one)."""

    def __init__(self, world: GeometricWorld, covariance: str = "anisotropic", max_match_px: float = 3.0):
        self.world = world
        self.covariance = covariance
        self.max_match_px = max_match_px

    def _index(self, image) -> int:
        return int(image[0, 0]) * 256 + int(image[0, 1])

    def detect(self, image, mask=None) -> np.ndarray:
        i = self._index(image)
        if i in self.world.blank:
            return np.zeros((0, 2))
        _, uv = self.world.visible(i)
        if mask is not None:
            p = np.clip(np.round(uv).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
            uv = uv[mask[p[:, 1], p[:, 0]]]
        return uv[np.random.default_rng(i).permutation(len(uv))]  # no spatial order, as a grid spread

    def _reported(self, cov: np.ndarray) -> np.ndarray:
        if self.covariance == "anisotropic":
            return cov
        if self.covariance == "isotropic":
            return 0.5 * np.trace(cov, axis1=1, axis2=2)[:, None, None] * np.eye(2)
        return np.broadcast_to(np.eye(2), cov.shape).copy()

    def track(self, ref_image, cur_image, ref_kps, predicted=None) -> OracleResult:
        w, n = self.world, len(ref_kps)
        r, c = self._index(ref_image), self._index(cur_image)
        valid = np.zeros(n, bool)
        kps = np.zeros((n, 2))
        cov = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
        if c in w.blank or n == 0:
            return OracleResult(kps, valid, cov)
        ids_ref, uv_ref = w.visible(r)
        ids_cur, uv_cur = w.visible(c)
        if len(ids_ref) == 0 or len(ids_cur) == 0:
            return OracleResult(kps, valid, cov)
        dist, nn = cKDTree(uv_ref).query(ref_kps)
        pid = ids_ref[nn]
        pos = np.searchsorted(ids_cur, pid)
        pos = np.minimum(pos, len(ids_cur) - 1)
        valid = (dist <= self.max_match_px) & (ids_cur[pos] == pid)
        noise = np.einsum("nij,nj->ni", w._chol[pid], w.rng.standard_normal((n, 2)))
        kps = np.where(valid[:, None], uv_cur[pos] + noise, 0.0)
        cov = np.where(valid[:, None, None], self._reported(w.cov[pid]), cov)
        return OracleResult(kps, valid, cov)


def geometric_sequence(world: GeometricWorld, name: str = "geometric") -> Sequence:
    """A Sequence of placeholder images (2x2 uint8 encoding the frame index) with ground truth."""

    def load(i: int) -> Frame:
        img = np.array([[i // 256, i % 256], [0, 0]], np.uint8)
        return Frame(float(world.timestamps[i]), img, index=i)

    return Sequence(name, "synthetic", world.camera, world.timestamps, load, world.T_wc.copy())
