"""Fine-tuning the learned tracker through the bundle adjustment (`momentba train pose`).

The BA is differentiable by the implicit function theorem (`momentba_plugin.ba.ba_layer`), so a
pose error trains the tracker: both where it puts a match (mu) and how much it trusts it (Sigma).
One step takes a window of `window` frames k, k + gap, ..., k + (window - 1) gap of a synthetic
render sequence (training scenes only, never ../shared/data) and up to `points` Shi-Tomasi
keypoints of the first frame with a true match (depth + poses, `geometry.correspondence`), then:

  1. descriptors of the window's images from the network (differentiable);
  2. response maps of the keypoints in every later frame where they are visible, over (2R+1)^2
     windows centred on the true position plus a uniform +-max_offset px prediction error (what the
     tracker's final level sees from a keyframe's keypoints);
  3. sub-pixel peaks mu and moment covariances Sigma (`momentba_plugin.covariance`, px^2);
  4. a local BA (`ba_layer`) over the window's poses and the points: the first two frames fixed at
     their true poses (gauge and scale), the others and the points free (started near the truth);
     observations in the first frame at the keypoints with W = I px^-2, in the others at mu with
     W = Sigma^-1; Huber as in the VO; a point enters when its peak is interior in at least two
     later frames;
  5. loss = mean over the free frames of their pose error |phi| + |rho| / d_med (phi, rho of
     log(T_cw_est T_cw_true^-1), rad; d_med the median point depth in the first frame, m)
     + ce_weight * cross-entropy of softmax(C / tau) at the true positions (it keeps the descriptors
     discriminative where the BA gives little gradient).

With window 3 this is the three-view problem of earlier versions. tau is held at its calibrated
value while tuning; `momentba train pose` recalibrates it afterwards. The same `window_loss`
without gradients evaluates a network on fixed held-out windows (`pose_errors`), and
`held_out_change` gives the paired change with its bootstrap interval over held-out sequences.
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
from momentba_plugin.evaluation.statistics import bootstrap_change, bootstrap_ratio_of_means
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
#: fewest keypoints a window keeps, and fewest observations each free frame needs
MIN_POINTS = 20
#: the border (px) inside which keypoints and their true matches must lie (the (2R+1)^2 windows fit)
BORDER = 24


@dataclass
class PoseTuningConfig:
    """steps: optimiser steps (one window each); scenes / held_out: synthetic scenes to tune on and
    to evaluate on; sequences / held_out_sequences: renders (seeds) per scene; frames: frames
    rendered per sequence; window: frames per window (3-8); gap: frame step inside a window;
    held_out_stride: frame step between the starts of held-out windows (training windows start at
    every frame); points: keypoints per window; radius: window half-size (px); max_offset: simulated
    prediction error (px); lr: Adam learning rate; ce_weight: weight of the cross-entropy term;
    eig_min / eig_max / sigma_w: covariance clamp (px^2) and window (px), as the tracker's;
    eval_windows: most held-out windows in the before/after evaluation (spread over the held-out
    sequences); threads: torch threads."""

    steps: int = 150
    seed: int = 0
    scenes: tuple = ("room", "corridor", "hospital", "boxes", "street")
    held_out: tuple = ("office", "warehouse")
    sequences: int = 2
    held_out_sequences: int = 24
    frames: int = 30
    window: int = 5
    gap: int = 3
    held_out_stride: int = 6
    points: int = 200
    radius: int = 20
    max_offset: float = 3.0
    lr: float = 1e-4
    ce_weight: float = 0.05
    eig_min: float = TrackerOptions.eig_min  # the covariance settings the tracker uses (px², px)
    eig_max: float = TrackerOptions.eig_max
    sigma_w: float = TrackerOptions.sigma_w
    eval_windows: int = 120
    log_every: int = 10
    threads: int = 1

    def __post_init__(self):
        self.scenes, self.held_out = tuple(self.scenes), tuple(self.held_out)
        for name in ("steps", "points", "radius", "gap", "eval_windows", "log_every", "sequences",
                     "held_out_sequences", "held_out_stride"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"pose tuning: {name} must be >= 1, got {getattr(self, name)!r}")
        if not 3 <= int(self.window) <= 8:
            raise ConfigError(f"pose tuning: window must be 3-8 frames (two fixed, at least one free), got {self.window!r}")
        if self.frames < self.span + 1:
            raise ConfigError(f"pose tuning: frames ({self.frames}) must be >= (window - 1) * gap + 1 ({self.span + 1})")

    @property
    def span(self) -> int:
        """Frames from a window's first frame to its last."""
        return (int(self.window) - 1) * int(self.gap)

    @classmethod
    def from_dict(cls, d: dict, source: str = "pose tuning config") -> "PoseTuningConfig":
        return config_from_mapping(cls, d, source)


@dataclass
class Window:
    """F frames of one synthetic sequence and the tracks of the first frame's keypoints into the others.

    images: (F, H, W) float32 grey in [0, 1]; T_wc: (F, 4, 4) true camera-to-world poses; K: (3, 3);
    kps: (N, 2) px in frame 0; truth: (F - 1, N, 2) px, true matches in frames 1..F-1; visible:
    (F - 1, N) bool, the true match is visible there (not occluded, inside the border);
    points_w: (N, 3) m, world; sequence: which render it comes from (scene:seed, for grouping)."""

    images: np.ndarray
    T_wc: np.ndarray
    K: np.ndarray
    kps: np.ndarray
    truth: np.ndarray
    visible: np.ndarray
    points_w: np.ndarray
    sequence: str = ""


def render_windows(scenes, cfg: PoseTuningConfig, seed: int, stride: int = 1) -> list:
    """The windows (k, k + gap, ...) starting every `stride` frames of `cfg.frames`-frame renders of
    `scenes` (seed `seed`); a frame is rendered only when a window uses it."""
    from momentba_plugin import synth

    out = []
    for name in scenes:
        seq = synth.render_sequence(name, cfg.frames, seed=seed)
        rendered = {}
        for k in range(0, cfg.frames - cfg.span, stride):
            idx = [k + j * cfg.gap for j in range(cfg.window)]
            frames = [rendered.setdefault(i, seq.render(i)) for i in idx]
            win = make_window(frames, seq.T_wc[idx], seq.camera, cfg.points, f"{name}:{seed}")
            if win is not None:
                out.append(win)
    return out


def make_window(frames, T_wc, camera, n_points: int, sequence: str = "") -> Window | None:
    """Keypoints of frames[0] with their true matches in the others; None when fewer than MIN_POINTS
    are visible in at least two later frames or a later frame sees fewer than MIN_POINTS of them."""
    grey = [to_grey_float32(f.image, "synthetic render") for f in frames]
    kps = select_keypoints(shi_tomasi_score(grey[0]), grey[0].shape, DetectorOptions(num_features=n_points, border=BORDER))
    truth, visible = [], []
    for j in range(1, len(frames)):
        uv, vis = true_correspondences(kps, frames[0].depth, T_wc[0], T_wc[j], camera, frames[j].depth)
        truth.append(uv)
        visible.append(vis & camera.in_image(uv, border=BORDER))
    visible = np.stack(visible)
    keep = visible.sum(0) >= 2
    if keep.sum() < MIN_POINTS or (visible[:, keep].sum(1) < MIN_POINTS).any():
        return None
    kps = kps[keep]
    z = frames[0].depth[np.rint(kps[:, 1]).astype(int), np.rint(kps[:, 0]).astype(int)].astype(np.float64)
    points_w = transform_points(T_wc[0], camera.unproject(kps, z))
    truth = np.stack([np.where(v[keep, None], t[keep], 0.0) for t, v in zip(truth, visible)])
    return Window(np.stack(grey), np.asarray(T_wc, np.float64), np.asarray(camera.K, np.float64), kps,
                  truth, visible[:, keep], points_w, sequence)


def window_loss(net, win: Window, cfg: PoseTuningConfig, tau: float, rng: np.random.Generator):
    """(loss tensor, stats dict, BALayerReport) of one window (see the module docstring).
    Differentiable in the network's parameters unless called under torch.no_grad(); after
    backward, report.backward_ok is False where the BA gave no gradient (a singular or
    ill-conditioned Hessian at the solution: its pose term then contributes nothing). stats:
    pose_deg, rot_deg, trans_rel (means over the free frames), ce, within1 (fraction of the
    visible tracks within 1 px of the truth)."""
    n_frames, n = win.T_wc.shape[0], len(win.kps)
    H, W = win.images.shape[1:]
    _, desc = net(torch.from_numpy(win.images)[:, None])
    mh, mw = desc.shape[-2:]
    desc_flat = F.normalize(desc, dim=1).permute(0, 2, 3, 1).reshape(-1, desc.shape[1])
    ref = sample_descriptors(desc_flat, win.kps, STRIDE, (mh, mw), 0)
    frame_of, point_of = np.nonzero(win.visible)  # tracks: (later frame - 1, keypoint), frame-major
    truth = win.truth[frame_of, point_of]
    centres = truth + rng.uniform(-cfg.max_offset, cfg.max_offset, truth.shape)
    win_maps = make_windows(centres, cfg.radius, STRIDE, (mh, mw), (H, W), (frame_of + 1) * mh * mw)
    resp = correlate(desc_flat, ref[torch.from_numpy(point_of)], win_maps)  # (T, S, S)
    valid = torch.from_numpy(win_maps.valid)
    mu, _, border = subpixel_peak(resp, valid)
    Sigma = moment_covariance(resp, mu, tau=tau, sigma_w=cfg.sigma_w, eig_min=cfg.eig_min, eig_max=cfg.eig_max,
                              valid=valid)
    uv_track = torch.from_numpy((win_maps.origin - cfg.radius).astype(np.float64)) + mu.double()
    interior = border.numpy() == 0
    seen = np.bincount(point_of[interior], minlength=n)
    point_in = seen >= 2  # a point enters the BA with interior peaks in two later frames
    track_in = interior & point_in[point_of]

    # BA problem: poses 0..F-1, points; observations: frame 0 (fixed uv, W = I), then the tracks.
    cam_idx = np.r_[np.zeros(int(point_in.sum()), int), frame_of[track_in] + 1]
    pt_all = np.r_[np.flatnonzero(point_in), point_of[track_in]]
    used = torch.from_numpy(track_in)
    uv = torch.cat([torch.from_numpy(win.kps[point_in]), uv_track[used]])
    eye = torch.eye(2, dtype=torch.float64)
    info = torch.cat([eye.expand(int(point_in.sum()), 2, 2), torch.linalg.inv(Sigma.double()[used])])
    T_cw_true = se3_inverse(win.T_wc)
    depth_med = float(np.median(transform_points(T_cw_true[0], win.points_w)[:, 2]))
    start = T_cw_true.copy()
    for j in range(2, n_frames):
        start[j] = _perturb(T_cw_true[j], rng, 0.01, 0.01 * depth_med)
    points0 = win.points_w + rng.normal(0.0, 0.005 * depth_med, (n, 3))
    keep = np.zeros(n, bool)
    keep[point_in] = _well_posed_points(start, points0[point_in], cam_idx, np.cumsum(point_in)[pt_all] - 1,
                                        uv, info, win.K, depth_med)
    obs = keep[pt_all]
    report = BALayerReport()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BAGradientWarning)  # counted through `report` instead
        T_est, _ = ba_layer(start, points0[keep], cam_idx[obs], np.cumsum(keep)[pt_all[obs]] - 1, uv[obs], info[obs],
                            win.K, fixed=(0, 1), report=report)
    rots, transes = [], []
    for j in range(2, n_frames):
        xi = lie_torch.se3_log(T_est[j] @ torch.from_numpy(se3_inverse(T_cw_true[j])))
        rots.append(torch.linalg.vector_norm(xi[3:]))
        transes.append(torch.linalg.vector_norm(xi[:3]) / depth_med)
    rot, trans = torch.stack(rots).mean(), torch.stack(transes).mean()
    pose = rot + trans

    ce, _ = window_cross_entropy(resp, valid, truth - win_maps.origin + cfg.radius, tau)
    err = np.linalg.norm(uv_track.detach().numpy() - truth, axis=1)
    stats = {"pose_deg": float(np.degrees(pose.item())), "rot_deg": float(np.degrees(rot.item())),
             "trans_rel": float(trans.item()), "ce": float(ce.item()), "within1": float(np.mean(err <= 1.0))}
    return pose + cfg.ce_weight * ce, stats, report


def _well_posed_points(T_cw, points, cam_idx, pt_idx, uv, info, K, depth_med, max_depth_ratio=10.0):
    """(P,) bool: points that a plain (numpy) solve of the same BA keeps in front of the first camera and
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


def pose_errors(net, windows, cfg: PoseTuningConfig, tau: float, seed: int) -> dict:
    """Mean pose error (deg-equivalent), rotation error (deg), relative translation error and
    within-1-px fraction over `windows`, without gradients, plus ``per_window`` (each window's
    stats and its sequence); the random prediction errors and start poses come from `seed` (the
    same for every network)."""
    rows = []
    with torch.no_grad():
        for i, win in enumerate(windows):
            rows.append(window_loss(net, win, cfg, tau, np.random.default_rng([seed, i]))[1] | {"sequence": win.sequence})
    keys = ("pose_deg", "rot_deg", "trans_rel", "within1")
    return {k: float(np.mean([r[k] for r in rows])) for k in keys} | {"windows": len(rows), "per_window": rows}


def held_out_change(before: dict, after: dict, statistic: str = "pose_deg", seed: int = 0) -> dict:
    """Change of the mean `statistic` over the same held-out windows, mean(after) / mean(before) - 1,
    with its 95 % bootstrap interval (`evaluation.statistics.bootstrap_ratio_of_means`: held-out
    sequences, then their windows, resampled with replacement, as they were drawn): {change, low,
    high, baseline, treatment, sequences, pairs, significant, per_window}; significant: the interval
    lies below 0 (the mean error dropped by more than its interval); per_window: the mean of the
    per-window relative changes with its interval (`bootstrap_change`), which small errors that grow
    dominate."""
    pairs = {}
    for b, a in zip(before["per_window"], after["per_window"]):
        pairs.setdefault(b["sequence"], []).append((b[statistic], a[statistic]))
    change = bootstrap_ratio_of_means(pairs, seed=seed)
    per_window = bootstrap_change(pairs, seed=seed)
    return change | {"significant": change["high"] is not None and change["high"] < 0.0,
                     "per_window": {k: per_window[k] for k in ("change", "low", "high")}}


def held_out_windows(cfg: PoseTuningConfig) -> list:
    """The fixed held-out windows: `held_out_sequences` renders per held-out scene (seeds seed +
    1000 + k), windows every `held_out_stride` frames, at most `eval_windows` spread evenly."""
    windows = [w for k in range(cfg.held_out_sequences)
               for w in render_windows(cfg.held_out, cfg, cfg.seed + 1000 + k, stride=cfg.held_out_stride)]
    step = max(1, len(windows) // cfg.eval_windows)
    return windows[::step][: cfg.eval_windows]


def tune(net, tau: float, cfg: PoseTuningConfig, out_dir, *, progress=True):
    """Fine-tune `net` (a DescriptorNet, modified in place) for cfg.steps windows; write out_dir/LOG.
    Returns {"before": pose_errors, "after": pose_errors, "change": held_out_change} on the
    held-out windows."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    train_set = [w for k in range(cfg.sequences) for w in render_windows(cfg.scenes, cfg, cfg.seed + k)]
    held_out = held_out_windows(cfg)
    if not train_set or not held_out:
        raise ConfigError(f"pose tuning: no usable windows in scenes {cfg.scenes} / {cfg.held_out}")
    before = pose_errors(net, held_out, cfg, tau, cfg.seed + 2000)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    t0 = time.perf_counter()
    recent = []
    with open(out / LOG, "w") as log_file:
        log_file.write(f"# momentba train pose; config: {asdict(cfg)}; tau {tau:.5f}\n"
                       f"# held-out before: {without_rows(before)}\n"
                       "# step loss pose_deg rot_deg ce within1 no_ba_grad elapsed_s\n")
        for step in tqdm(range(cfg.steps), disable=not progress, desc="train pose"):
            rng = np.random.default_rng([cfg.seed, step])
            win = train_set[int(rng.integers(len(train_set)))]
            loss, stats, report = window_loss(net, win, cfg, tau, rng)
            opt.zero_grad()
            loss.backward()
            opt.step()
            recent.append(stats | {"loss": loss.item(), "no_ba_grad": float(report.backward_ok is False)})
            if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
                mean = {k: np.mean([s[k] for s in recent]) for k in recent[0]}
                recent = []
                cols = " ".join(f"{mean[k]:.4f}" for k in ("loss", "pose_deg", "rot_deg", "ce", "within1"))
                log_file.write(f"{step + 1} {cols} {mean['no_ba_grad']:.2f} {time.perf_counter() - t0:.0f}\n")
                log_file.flush()
        after = pose_errors(net, held_out, cfg, tau, cfg.seed + 2000)
        change = held_out_change(before, after, seed=cfg.seed)
        log_file.write(f"# held-out after: {without_rows(after)}\n# held-out change of pose_deg: {change}\n")
    return {"before": before, "after": after, "change": change}


def without_rows(errors: dict) -> dict:
    """A `pose_errors` result without its per-window rows (for logs and the weights' YAML)."""
    return {k: v for k, v in errors.items() if k != "per_window"}
