"""Synthetic bundle-adjustment problems with known ground truth and known pixel covariances.

Shared by tests/test_ba*.py and benchmarks/bench_ba.py. A camera moves sideways and forward through
a box of points (OpenCV frames, metres); every observation gets its own 2x2 pixel covariance Sigma
(px^2) and noise drawn from N(0, Sigma). Poses are ``T_cw`` (world -> camera).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from momentba_plugin.geometry.lie import make_pose, se3_exp, se3_inverse, so3_exp

K_DEFAULT = (500.0, 500.0, 320.0, 240.0)
IMAGE_SIZE = (640, 480)


@dataclass
class SynthBA:
    """A problem and its truth. ``uv`` noisy observations, ``cov`` their true Sigma (px^2),
    ``info = cov^-1``; ``T_init``/``points_init`` the perturbed start; ``outlier`` planted outliers."""

    T_true: np.ndarray
    points_true: np.ndarray
    T_init: np.ndarray
    points_init: np.ndarray
    cam_idx: np.ndarray
    pt_idx: np.ndarray
    uv: np.ndarray
    cov: np.ndarray
    info: np.ndarray
    K: tuple
    fixed: tuple
    outlier: np.ndarray

    def with_info(self, info: np.ndarray) -> "SynthBA":
        return replace(self, info=info)


def camera_track(n_cams: int, rng: np.random.Generator, step=(0.25, 0.0, 0.1), jitter_rad=0.02) -> np.ndarray:
    """``T_cw`` (n, 4, 4) of cameras moving along ``step`` (m per frame) and looking roughly along +z."""
    centres = np.arange(n_cams)[:, None] * np.asarray(step)[None, :]
    R_wc = so3_exp(rng.normal(scale=jitter_rad, size=(n_cams, 3)))
    return se3_inverse(make_pose(R_wc, centres))


def anisotropic_covariances(n: int, rng: np.random.Generator, sigma_major=(1.0, 3.0), sigma_minor=(0.2, 0.6)):
    """Random 2x2 covariances (px^2) with uniform orientation and the given axis std ranges (px)."""
    theta = rng.uniform(0.0, np.pi, n)
    s1 = rng.uniform(*sigma_major, n)
    s2 = rng.uniform(*sigma_minor, n)
    c, s = np.cos(theta), np.sin(theta)
    Rm = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    D = np.zeros((n, 2, 2))
    D[:, 0, 0], D[:, 1, 1] = s1 ** 2, s2 ** 2
    return Rm @ D @ np.swapaxes(Rm, 1, 2)


def project(T_cw, points, cam_idx, pt_idx, K):
    """Pixels (O, 2) and depths (O,) of the observed points."""
    fx, fy, cx, cy = K
    Xc = np.einsum("oij,oj->oi", T_cw[cam_idx, :3, :3], points[pt_idx]) + T_cw[cam_idx, :3, 3]
    return np.stack([fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy], 1), Xc[:, 2]


def make_problem(n_cams=10, n_points=1000, seed=0, *, K=K_DEFAULT, n_fixed=2, keep_prob=0.9, min_views=2,
                 track_length=(5, 11),
                 noise_scale=1.0, outlier_fraction=0.0, outlier_px=(15.0, 40.0), rot_noise=0.01,
                 trans_noise=0.05, point_noise=0.15, cov=None) -> SynthBA:
    """A local-BA-like problem: ``n_cams`` poses (first ``n_fixed`` fixed at the truth), ``n_points``
    points each seen by at least ``min_views`` cameras: a point is tracked over a random window of
    ``track_length`` consecutive frames (uniform integer range) and each visible view in it is kept
    with probability ``keep_prob``.

    Noise: N(0, noise_scale^2 Sigma) with Sigma from `anisotropic_covariances` (or ``cov(n, rng)``).
    Start: free poses perturbed by exp(xi) with xi ~ N(0, diag(trans_noise^2, rot_noise^2)), points
    by N(0, point_noise^2 I) metres. Defaults give ~6.6 observations per point (10 cameras: ~6600 observations for 1000 points).
    """
    rng = np.random.default_rng(seed)
    T = camera_track(n_cams, rng)
    span_x = 0.25 * (n_cams - 1)
    cams, pts, keep_points = [], [], []
    points = np.zeros((0, 3))
    while len(keep_points) < n_points:
        cand = np.column_stack([rng.uniform(-3.0, span_x + 3.0, 4 * n_points), rng.uniform(-2.5, 2.5, 4 * n_points),
                                rng.uniform(4.0, 12.0, 4 * n_points) + 0.1 * (n_cams - 1)])
        c = np.repeat(np.arange(n_cams), len(cand))
        p = np.tile(np.arange(len(cand)), n_cams)
        uv, z = project(T, cand, c, p, K)
        vis = (z > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < IMAGE_SIZE[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < IMAGE_SIZE[1])
        length = rng.integers(track_length[0], track_length[1] + 1, len(cand))
        start = (rng.random(len(cand)) * (np.maximum(n_cams - length, 0) + 1)).astype(np.int64)
        vis &= (c >= start[p]) & (c < start[p] + length[p]) & (rng.random(vis.size) < keep_prob)
        views = np.bincount(p[vis], minlength=len(cand))
        good = np.flatnonzero(views >= min_views)[: n_points - len(keep_points)]
        remap = np.full(len(cand), -1)
        remap[good] = np.arange(good.size) + len(points)
        sel = vis & (remap[p] >= 0)
        cams.append(c[sel])
        pts.append(remap[p[sel]])
        points = np.vstack([points, cand[good]])
        keep_points.extend(good.tolist())
    cam_idx = np.concatenate(cams)
    pt_idx = np.concatenate(pts)
    order = np.lexsort((cam_idx, pt_idx))
    cam_idx, pt_idx = cam_idx[order], pt_idx[order]
    n_obs = cam_idx.size
    Sigma = anisotropic_covariances(n_obs, rng) if cov is None else cov(n_obs, rng)
    uv_true, _ = project(T, points, cam_idx, pt_idx, K)
    noise = (np.linalg.cholesky(Sigma) @ rng.normal(size=(n_obs, 2, 1)))[..., 0] * noise_scale
    uv = uv_true + noise
    outlier = np.zeros(n_obs, dtype=bool)
    if outlier_fraction > 0:
        idx = rng.choice(n_obs, int(round(outlier_fraction * n_obs)), replace=False)
        ang = rng.uniform(0, 2 * np.pi, idx.size)
        mag = rng.uniform(*outlier_px, idx.size)
        uv[idx] += np.column_stack([np.cos(ang), np.sin(ang)]) * mag[:, None]
        outlier[idx] = True
    xi = np.column_stack([rng.normal(scale=trans_noise, size=(n_cams, 3)), rng.normal(scale=rot_noise, size=(n_cams, 3))])
    xi[:n_fixed] = 0.0
    T_init = se3_exp(xi) @ T
    points_init = points + rng.normal(scale=point_noise, size=points.shape)
    return SynthBA(T_true=T, points_true=points, T_init=T_init, points_init=points_init, cam_idx=cam_idx,
                   pt_idx=pt_idx, uv=uv, cov=Sigma, info=np.linalg.inv(Sigma), K=tuple(K),
                   fixed=tuple(range(n_fixed)), outlier=outlier)


def isotropic_info(cov: np.ndarray) -> np.ndarray:
    """Information of the isotropic variant ``tr(Sigma)/2 I``."""
    return np.eye(2)[None] / (0.5 * np.trace(cov, axis1=1, axis2=2))[:, None, None]


def constant_info(n: int) -> np.ndarray:
    """Information of the constant variant ``1 px^2 I``."""
    return np.repeat(np.eye(2)[None], n, axis=0)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray):
    """Per pose: rotation error (rad) and camera-centre error (m)."""
    dR = np.swapaxes(T_true[:, :3, :3], 1, 2) @ T_est[:, :3, :3]
    ang = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    c_est = se3_inverse(T_est)[:, :3, 3]
    c_true = se3_inverse(T_true)[:, :3, 3]
    return ang, np.linalg.norm(c_est - c_true, axis=1)
