"""Fine-tuning the learned tracker through the bundle adjustment (`momentba train pose`).

The BA is differentiable by the implicit function theorem (`momentba_plugin.ba.ba_layer`), so a
pose error trains the tracker: both where it puts a match (mu) and how much it trusts it (Sigma).
One step takes a triplet of frames (a, b, c) = (k, k + gap, k + 2 gap) of a synthetic render
sequence (training scenes only, never ../shared/data) and up to `points` Shi-Tomasi keypoints of a
with a visible true match in b and c (depth + poses, `geometry.correspondence`), then:

  1. descriptors of the three images from the network (differentiable);
  2. response maps of the keypoints in b and c over (2R+1)^2 windows centred on the true position
     plus a uniform +-max_offset px prediction error (what the tracker's final level sees);
  3. sub-pixel peaks mu and moment covariances Sigma (`momentba_plugin.covariance`, px^2);
  4. a local BA (`ba_layer`) over the three poses and the points: a and b fixed at their true poses
     (gauge and scale), c and the points free (started near the truth); observations in a at the
     keypoints with W = I px^-2, in b and c at mu with W = Sigma^-1; Huber as in the VO;
  5. loss = pose error of c, |phi| + |rho| / d_med (phi, rho of log(T_cw_est T_cw_true^-1), rad;
     d_med the median point depth in a, m) + ce_weight * cross-entropy of softmax(C / tau) at the
     true positions (it keeps the descriptors discriminative where the BA gives little gradient).

tau is held at its calibrated value while tuning; `momentba train pose` recalibrates it afterwards.
The same `triplet_loss` without gradients evaluates a network: `pose_errors`.
"""
from __future__ import annotations

import logging
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from momentba_plugin.ba import BAGradientWarning, BALayerReport, ba_layer, solve_ba
from momentba_plugin.covariance import moment_covariance, subpixel_peak
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.correlation import correlate, make_windows, sample_descriptors
from momentba_plugin.frontend.detector import DetectorOptions, select_keypoints, shi_tomasi_score
from momentba_plugin.frontend.image import to_grey_float32
from momentba_plugin.frontend.network import STRIDE
from momentba_plugin.frontend.tracker import TrackerOptions
from momentba_plugin.geometry import lie_torch
from momentba_plugin.geometry.correspondence import true_correspondences
from momentba_plugin.geometry.lie import se3_exp, se3_inverse, transform_points
from momentba_plugin.train.descriptors import window_cross_entropy
from momentba_plugin.train.options import config_from_mapping

log = logging.getLogger(__name__)

LOG = "pose_tuning_log.txt"


@dataclass
class PoseTuningConfig:
    """steps: optimiser steps (one triplet each); scenes / held_out: synthetic scenes to tune on and
    to evaluate on; frames: frames rendered per scene; gap: frame step inside a triplet; points:
    keypoints per triplet; radius: window half-size (px); max_offset: simulated prediction error
    (px); lr: Adam learning rate; ce_weight: weight of the cross-entropy term; eig_min / eig_max /
    sigma_w: covariance clamp (px^2) and window (px), as the tracker's; eval_triplets: held-out
    triplets in the before/after evaluation."""

    steps: int = 150
    seed: int = 0
    scenes: tuple = ("room", "corridor", "hospital", "boxes", "street")
    held_out: tuple = ("office", "warehouse")
    sequences: int = 2
    frames: int = 30
    gap: int = 6
    points: int = 200
    radius: int = 20
    max_offset: float = 3.0
    lr: float = 1e-4
    ce_weight: float = 0.05
    eig_min: float = TrackerOptions.eig_min  # the covariance settings the tracker uses (px², px)
    eig_max: float = TrackerOptions.eig_max
    sigma_w: float = TrackerOptions.sigma_w
    eval_triplets: int = 8
    log_every: int = 10
    threads: int = 1

    def __post_init__(self):
        self.scenes, self.held_out = tuple(self.scenes), tuple(self.held_out)
        if self.frames < 2 * self.gap + 1:
            raise ConfigError(f"pose tuning: frames ({self.frames}) must be >= 2 * gap + 1 ({2 * self.gap + 1})")
        for name in ("steps", "points", "radius", "gap", "eval_triplets", "log_every", "sequences"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"pose tuning: {name} must be >= 1, got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, d: dict, source: str = "pose tuning config") -> "PoseTuningConfig":
        return config_from_mapping(cls, d, source)


@dataclass
class Triplet:
    """Three frames a, b, c of one synthetic sequence and the tracks of a's keypoints into b and c.

    images: (3, H, W) float32 grey in [0, 1]; T_wc: (3, 4, 4) true camera-to-world poses; K: (3, 3);
    kps: (N, 2) px in a; truth: (2, N, 2) px, true matches in b and c; points_w: (N, 3) m, world."""

    images: np.ndarray
    T_wc: np.ndarray
    K: np.ndarray
    kps: np.ndarray
    truth: np.ndarray
    points_w: np.ndarray


def render_triplets(scenes, cfg: PoseTuningConfig, seed: int) -> list:
    """Every triplet (k, k + gap, k + 2 gap) of `cfg.frames`-frame renders of `scenes` (seed `seed`)."""
    from momentba_plugin import synth

    out = []
    for name in scenes:
        seq = synth.render_sequence(name, cfg.frames, seed=seed)
        frames = [seq.render(i) for i in range(cfg.frames)]
        for k in range(cfg.frames - 2 * cfg.gap):
            idx = (k, k + cfg.gap, k + 2 * cfg.gap)
            trip = make_triplet([frames[i] for i in idx], seq.T_wc[list(idx)], seq.camera, cfg.points)
            if trip is not None:
                out.append(trip)
    return out


def make_triplet(frames, T_wc, camera, n_points: int) -> Triplet | None:
    """Keypoints of frames[0] visible in frames[1] and [2], with their true matches; None if < 20."""
    grey = [to_grey_float32(f.image, "synthetic render") for f in frames]
    kps = select_keypoints(shi_tomasi_score(grey[0]), grey[0].shape, DetectorOptions(num_features=n_points, border=24))
    truth, visible = [], np.ones(len(kps), bool)
    for j in (1, 2):
        uv, vis = true_correspondences(kps, frames[0].depth, T_wc[0], T_wc[j], camera, frames[j].depth)
        truth.append(uv)
        visible &= vis
    keep = visible & camera.in_image(truth[0], border=24) & camera.in_image(truth[1], border=24)
    if keep.sum() < 20:
        return None
    kps = kps[keep]
    z = frames[0].depth[np.rint(kps[:, 1]).astype(int), np.rint(kps[:, 0]).astype(int)].astype(np.float64)
    points_w = transform_points(T_wc[0], camera.unproject(kps, z))
    return Triplet(np.stack(grey), np.asarray(T_wc, np.float64), np.asarray(camera.K, np.float64), kps,
                   np.stack([t[keep] for t in truth]), points_w)


def triplet_loss(net, trip: Triplet, cfg: PoseTuningConfig, tau: float, rng: np.random.Generator):
    """(loss tensor, stats dict, BALayerReport) of one triplet (see the module docstring).
    Differentiable in the network's parameters unless called under torch.no_grad(); after
    backward, report.backward_ok is False where the BA gave no gradient (a singular or
    ill-conditioned Hessian at the solution: its pose term then contributes nothing)."""
    n = len(trip.kps)
    H, W = trip.images.shape[1:]
    _, desc = net(torch.from_numpy(trip.images)[:, None])
    mh, mw = desc.shape[-2:]
    desc_flat = F.normalize(desc, dim=1).permute(0, 2, 3, 1).reshape(-1, desc.shape[1])
    ref = sample_descriptors(desc_flat, trip.kps, STRIDE, (mh, mw), 0)
    truth = trip.truth.reshape(2 * n, 2)
    centres = truth + rng.uniform(-cfg.max_offset, cfg.max_offset, truth.shape)
    win = make_windows(centres, cfg.radius, STRIDE, (mh, mw), (H, W), np.repeat([mh * mw, 2 * mh * mw], n))
    resp = correlate(desc_flat, ref.repeat(2, 1), win)  # (2n, S, S): b's maps, then c's
    valid = torch.from_numpy(win.valid)
    mu, _, border = subpixel_peak(resp, valid)
    Sigma = moment_covariance(resp, mu, tau=tau, sigma_w=cfg.sigma_w, eig_min=cfg.eig_min, eig_max=cfg.eig_max,
                              valid=valid)
    uv_track = torch.from_numpy((win.origin - cfg.radius).astype(np.float64)) + mu.double()
    both = (border.numpy() == 0).reshape(2, n).all(0)  # a point enters the BA when its peaks in b and c are interior
    used = torch.from_numpy(np.tile(both, 2))

    # BA problem: poses (a, b, c), points n; observations a (fixed uv, W = I), then b and c tracks.
    m = int(both.sum())
    uv = torch.cat([torch.from_numpy(trip.kps[both]), uv_track[used]])
    eye = torch.eye(2, dtype=torch.float64)
    info = torch.cat([eye.expand(m, 2, 2), torch.linalg.inv(Sigma.double()[used])])
    cam_idx = np.repeat([0, 1, 2], m)
    pt_idx = np.tile(np.arange(m), 3)
    T_cw_true = se3_inverse(trip.T_wc)
    depth_med = float(np.median(transform_points(T_cw_true[0], trip.points_w)[:, 2]))
    start = T_cw_true.copy()
    start[2] = _perturb(T_cw_true[2], rng, 0.01, 0.01 * depth_med)
    points0 = trip.points_w[both] + rng.normal(0.0, 0.005 * depth_med, (m, 3))
    keep = _well_posed_points(start, points0, cam_idx, pt_idx, uv, info, trip.K, depth_med)
    obs = keep[pt_idx]
    report = BALayerReport()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BAGradientWarning)  # counted through `report` instead
        T_est, _ = ba_layer(start, points0[keep], cam_idx[obs], np.cumsum(keep)[pt_idx[obs]] - 1, uv[obs], info[obs],
                            trip.K, fixed=(0, 1), report=report)
    xi = lie_torch.se3_log(T_est[2] @ torch.from_numpy(se3_inverse(T_cw_true[2])))
    rot, trans = torch.linalg.vector_norm(xi[3:]), torch.linalg.vector_norm(xi[:3]) / depth_med
    pose = rot + trans

    ce, _ = window_cross_entropy(resp, valid, truth - win.origin + cfg.radius, tau)
    err = np.linalg.norm(uv_track.detach().numpy() - truth, axis=1)
    stats = {"pose_deg": float(np.degrees(pose.item())), "rot_deg": float(np.degrees(rot.item())),
             "trans_rel": float(trans.item()), "ce": float(ce.item()), "within1": float(np.mean(err <= 1.0))}
    return pose + cfg.ce_weight * ce, stats, report


def _well_posed_points(T_cw, points, cam_idx, pt_idx, uv, info, K, depth_med, max_depth_ratio=10.0):
    """(P,) bool: points that a plain (numpy) solve of the same BA keeps in front of camera a and
    closer than max_depth_ratio x the median depth. Wrong tracks that agree with a point at
    infinity make its Hessian block singular, and `ba_layer` then gives no gradient at all; the VO
    culls such points too."""
    res = solve_ba(T_cw, points, cam_idx, pt_idx, uv.detach().numpy(), info.detach().numpy(), K, fixed=(0, 1))
    z = transform_points(res.T_cw[0], res.points)[:, 2]
    return np.isfinite(z) & (z > 0) & (z < max_depth_ratio * depth_med)


def _perturb(T_cw: np.ndarray, rng, rot_rad: float, trans_m: float) -> np.ndarray:
    """T_cw moved by a random rotation (std rot_rad per axis) and translation (std trans_m per axis)."""
    xi = np.r_[rng.normal(0.0, trans_m, 3), rng.normal(0.0, rot_rad, 3)]
    return se3_exp(xi) @ T_cw


def pose_errors(net, triplets, cfg: PoseTuningConfig, tau: float, seed: int) -> dict:
    """Mean pose error (deg-equivalent), rotation error (deg) and within-1-px fraction over triplets,
    without gradients; the random prediction errors come from `seed` (same for every network)."""
    rows = []
    with torch.no_grad():
        for i, trip in enumerate(triplets):
            rows.append(triplet_loss(net, trip, cfg, tau, np.random.default_rng([seed, i]))[1])
    return {k: float(np.mean([r[k] for r in rows])) for k in ("pose_deg", "rot_deg", "trans_rel", "within1")} | {
        "triplets": len(rows)}


def tune(net, tau: float, cfg: PoseTuningConfig, out_dir, *, progress=True):
    """Fine-tune `net` (a DescriptorNet, modified in place) for cfg.steps triplets; write out_dir/LOG.
    Returns {"before": pose_errors, "after": pose_errors} on the held-out scenes."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    train_set = [t for k in range(cfg.sequences) for t in render_triplets(cfg.scenes, cfg, cfg.seed + k)]
    held_out = render_triplets(cfg.held_out, cfg, cfg.seed + 1000)
    held_out = held_out[:: max(1, len(held_out) // cfg.eval_triplets)][: cfg.eval_triplets]  # spread over scenes
    if not train_set or not held_out:
        raise ConfigError(f"pose tuning: no usable triplets in scenes {cfg.scenes} / {cfg.held_out}")
    before = pose_errors(net, held_out, cfg, tau, cfg.seed + 2000)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    t0 = time.perf_counter()
    window = []
    with open(out / LOG, "w") as log_file:
        log_file.write(f"# momentba train pose; config: {asdict(cfg)}; tau {tau:.5f}\n"
                       f"# held-out before: {before}\n# step loss pose_deg rot_deg ce within1 no_ba_grad elapsed_s\n")
        for step in tqdm(range(cfg.steps), disable=not progress, desc="train pose"):
            rng = np.random.default_rng([cfg.seed, step])
            trip = train_set[int(rng.integers(len(train_set)))]
            loss, stats, report = triplet_loss(net, trip, cfg, tau, rng)
            opt.zero_grad()
            loss.backward()
            opt.step()
            window.append(stats | {"loss": loss.item(), "no_ba_grad": float(report.backward_ok is False)})
            if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
                mean = {k: np.mean([s[k] for s in window]) for k in window[0]}
                window = []
                cols = " ".join(f"{mean[k]:.4f}" for k in ("loss", "pose_deg", "rot_deg", "ce", "within1"))
                log_file.write(f"{step + 1} {cols} {mean['no_ba_grad']:.2f} {time.perf_counter() - t0:.0f}\n")
                log_file.flush()
        after = pose_errors(net, held_out, cfg, tau, cfg.seed + 2000)
        log_file.write(f"# held-out after: {after}\n")
    return {"before": before, "after": after}
