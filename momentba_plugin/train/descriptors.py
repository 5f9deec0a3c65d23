"""Self-supervised training of the learned tracker's network (`momentba train descriptors`).

Each step draws a batch of pairs with exact correspondences: with probability `real_fraction` a
homography pair of a real frame (`train.handheld`: the training block of the `real_images` folder,
motion blur + photometric augmentation), else with probability `pair_fraction` a true
render pair (frames k and k+d of a momentba_plugin.synth sequence, matched through depth + poses,
occlusions removed; `pairs.render_pair`), otherwise two homographic + photometric warps of a
procedural image or (probability `render_fraction`) of a synthetic render. For every reference point
it computes the response C over a (2R+1)^2 window around a perturbed prediction exactly as the
tracker does (`frontend.correlation`), and minimises

    L = CE(softmax(C / tau_train), bilinear one-hot at the true position)   (descriptors)
      + score_weight * BCE(score, [argmax within 1.5 px of the truth])      (score head = reliability)
      + nll_weight * mean(1/2 e^T Sigma^-1 e + 1/2 log det Sigma)           (calibrated moments)

where Sigma is the moment covariance of softmax(C / tau_cov) about the sub-pixel peak mu
(`covariance.moment_covariance` with window sigma_w and eigenvalues clamped to [eig_min, eig_max]
px^2, the tracker's settings), e the true position minus mu (px), over the tracks whose peak is
within `nll_max_error_px` (3) px of the truth (gross errors are the robust kernel's business, as in the
tau calibration; but a gated NLL never sees the gross errors, so with learn_sigma_w it narrows
the window, which caps Sigma of exactly those: measured, sigma_w 15 -> 2.1 px and Sigma no longer
ranking the error of the valid tracks):
the Gaussian negative log-likelihood of the truth, up to the constant log 2 pi. tau_train (the
classifier's sharpness) and tau_cov (the covariance's scale, the tau the tracker is given when
`tau_from` is 'nll') are separate learned parameters (log-parameterised): with one shared tau the
cross-entropy, much the larger term, would set it. With `learn_sigma_w` / `learn_eig_min` the window
width and the eigenvalue floor are learned by the NLL as well (`Trainee`). The NLL reaches the
network too (through C), so the responses are trained to have calibrated moments.
Data for step k come from an RNG seeded with (seed, k), so a resumed run draws the same batches as
an uninterrupted one.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import yaml
from tqdm import tqdm

from momentba_plugin.covariance import moment_covariance, subpixel_peak
from momentba_plugin.covariance.spectral import clamp_eigenvalues
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.correlation import bilinear_sample, correlate, make_windows, sample_descriptors
from momentba_plugin.frontend.network import STRIDE, DescriptorNet, NetworkConfig
from momentba_plugin.frontend.tracker import TrackerOptions
from momentba_plugin.train.handheld import RealFrames, real_pair
from momentba_plugin.train.options import config_from_mapping
from momentba_plugin.train.pairs import View, homography_pair, render_pair
from momentba_plugin.train.procedural import procedural_image

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"
WEIGHTS = "descriptor_net.pt"
CONFIG = "descriptor_net.yaml"
LOG = "training_log.txt"


@dataclass
class TrainConfig:
    """steps: optimiser steps; batch: pairs per step; points: reference points per pair;
    crop: (height, width) of training images; radius: window half-size (px); max_offset: prediction
    error simulated around the truth (px); pair_fraction: share of true render pairs (depth + poses);
    max_gap: largest frame gap d of a render pair; render_frames: frames rendered per sequence (each
    scene with its own motion and with 'aggressive' motion, seed `seed`); render_fraction: share of
    the homography pairs warped from a synthetic render rather than a procedural image; nll_weight:
    weight of the moment NLL term; eig_min / eig_max / sigma_w: the covariance settings of that term
    (px^2, px; the tracker's defaults), their initial values where learned; tau_cov_init: initial
    tau_cov (response units); lr_covariance: peak learning rate of the covariance parameters (per
    step on their logs); learn_sigma_w, learn_eig_min: learn the window width / eigenvalue floor
    by the NLL; tau_from: which tau the written weights carry, 'nees' (re-fitted after training on
    held-out procedural pairs, `train.calibrate`) or 'nll' (tau_cov as trained); init_weights: a
    weights folder (`frontend.learned.load_network`) to start the network from (None: random init;
    tau_cov_init None then takes that folder's tau); real_images: folder of real grey frames
    (`train.handheld`; None: no real pairs); real_fraction: share of real pairs in a batch;
    blur_px / blur_prob: their motion-blur augmentation (px, probability per image); nll_max_error_px:
    the NLL covers the tracks whose argmax lies within this distance of the truth (px; .inf: all)."""

    steps: int = 3000
    seed: int = 0
    batch: int = 6
    points: int = 96
    crop: tuple = (128, 192)
    radius: int = 20
    max_offset: float = 6.0
    lr: float = 2e-3  #: the network's and tau_train's peak learning rate (one-cycle schedule)
    lr_covariance: float = 2e-2
    tau_init: float = 0.05
    tau_cov_init: float | None = 0.02
    learn_sigma_w: bool = False
    learn_eig_min: bool = False
    tau_from: str = "nees"
    init_weights: str | None = None
    real_images: str | None = None
    real_fraction: float = 0.0
    blur_px: float = 9.0
    blur_prob: float = 0.5
    score_weight: float = 0.2
    nll_weight: float = 0.1
    nll_max_error_px: float = 3.0
    eig_min: float = TrackerOptions.eig_min  # the covariance settings the tracker uses (px², px)
    eig_max: float = TrackerOptions.eig_max
    sigma_w: float = TrackerOptions.sigma_w
    pair_fraction: float = 0.5
    max_gap: int = 3
    render_frames: int = 6
    render_fraction: float = 0.5
    checkpoint_every: int = 250
    log_every: int = 50
    threads: int = 1  # 1 is faster than 2 while other jobs share the two cores
    network: dict = field(default_factory=lambda: NetworkConfig().to_dict())

    @classmethod
    def from_dict(cls, d: dict, source: str = "training config") -> "TrainConfig":
        cfg = config_from_mapping(cls, d, source)
        cfg.crop = tuple(cfg.crop)
        if cfg.tau_from not in ("nees", "nll"):
            raise ConfigError(f"{source}: tau_from: expected 'nees' or 'nll', got {cfg.tau_from!r}")
        if not 0.0 <= cfg.real_fraction <= 1.0:
            raise ConfigError(f"{source}: real_fraction: expected a share in [0, 1], got {cfg.real_fraction}")
        if cfg.real_fraction > 0 and not cfg.real_images:
            raise ConfigError(f"{source}: real_fraction={cfg.real_fraction} needs real_images (a folder of frames)")
        if cfg.tau_from == "nll" and cfg.nll_weight <= 0:
            raise ConfigError(f"{source}: tau_from 'nll' needs nll_weight > 0 (tau_cov is learned by the NLL)")
        return cfg


class Trainee(torch.nn.Module):
    """The network, the learned training temperature tau_train and the covariance's parameters:
    tau_cov and, where configured as learned, sigma_w (px) and eig_min (px^2), all log-parameterised."""

    def __init__(self, cfg: TrainConfig):
        super().__init__()
        self.net = DescriptorNet(NetworkConfig(**cfg.network))
        tau_cov = cfg.tau_cov_init
        if cfg.init_weights is not None:
            from momentba_plugin.frontend.learned import load_network
            net, meta = load_network(cfg.init_weights)
            if dict(meta["network"]) != dict(cfg.network):
                raise ConfigError(f"init_weights {cfg.init_weights}: network {meta['network']} is not the "
                                  f"configured {cfg.network}")
            self.net.load_state_dict(net.state_dict())
            tau_cov = float(meta["tau"]) if tau_cov is None else tau_cov
        if tau_cov is None:
            raise ConfigError("tau_cov_init: None needs init_weights (whose tau it then takes)")
        self.log_tau = torch.nn.Parameter(torch.tensor(float(np.log(cfg.tau_init))))
        self.log_tau_cov = torch.nn.Parameter(torch.tensor(float(np.log(tau_cov))))
        self.log_sigma_w = torch.nn.Parameter(torch.tensor(float(np.log(cfg.sigma_w))), requires_grad=cfg.learn_sigma_w)
        self.log_eig_min = torch.nn.Parameter(torch.tensor(float(np.log(cfg.eig_min))), requires_grad=cfg.learn_eig_min)

    def parameter_groups(self, cfg: TrainConfig) -> list:
        """Optimiser groups: the network and tau_train at `lr`, the covariance's log-parameters at
        `lr_covariance` (Adam moves a log-parameter by about its lr per step whatever the loss weight,
        so at the network's lr a fine-tuning run of a few hundred steps could not move tau_cov far)."""
        cov = [self.log_tau_cov, self.log_sigma_w, self.log_eig_min]
        return [{"params": [*self.net.parameters(), self.log_tau], "lr": cfg.lr},
                {"params": [p for p in cov if p.requires_grad], "lr": cfg.lr_covariance}]

    def covariance_settings(self) -> dict:
        """The covariance parameters as trained: tau (response units), sigma_w (px), eig_min (px^2)."""
        return {"tau": self.log_tau_cov.exp().item(), "sigma_w": self.log_sigma_w.exp().item(),
                "eig_min": self.log_eig_min.exp().item()}


def pair_source(cfg: TrainConfig, out_dir=None, progress=False):
    """Function rng -> Pair: a render pair (share `pair_fraction`) or a homography pair of a
    procedural image or (share `render_fraction`) of a crop of a synthetic render."""
    needs_renders = cfg.pair_fraction > 0 or cfg.render_fraction > 0
    pool = render_pool(cfg, out_dir, progress) if needs_renders else None
    frames = RealFrames(cfg.real_images) if cfg.real_fraction > 0 else None
    h, w = cfg.crop

    def homography_source(rng):
        if pool is not None and rng.uniform() < cfg.render_fraction:
            seq = pool.sequences[int(rng.integers(len(pool.sequences)))]
            img = seq[int(rng.integers(len(seq)))].image
            y0 = int(rng.integers(0, img.shape[0] - h - 64 + 1))
            x0 = int(rng.integers(0, img.shape[1] - w - 64 + 1))
            return img[y0:y0 + h + 64, x0:x0 + w + 64]
        return procedural_image(rng, h + 64, w + 64)

    def draw(rng):
        if frames is not None and rng.uniform() < cfg.real_fraction:
            return real_pair(rng, frames, frames.train, cfg.crop, cfg.points, blur_px=cfg.blur_px,
                             blur_prob=cfg.blur_prob)
        if pool is not None and rng.uniform() < cfg.pair_fraction:
            seq = pool.sequences[int(rng.integers(len(pool.sequences)))]
            gap = int(rng.integers(1, min(cfg.max_gap, len(seq) - 1) + 1))
            k = int(rng.integers(0, len(seq) - gap))
            a, b = (seq[k], seq[k + gap]) if rng.uniform() < 0.5 else (seq[k + gap], seq[k])
            return render_pair(rng, a, b, pool.camera, cfg.crop, cfg.points)
        return homography_pair(rng, homography_source(rng), cfg.crop, cfg.points)

    return draw


@dataclass
class RenderPool:
    """Rendered training sequences: camera (PinholeCamera) and sequences[s][k] = View of frame k."""

    camera: object
    sequences: list


def render_pool(cfg: TrainConfig, out_dir=None, progress=False) -> RenderPool:
    """Every synthetic scene rendered with its default motion and with 'aggressive' motion (seed
    `cfg.seed`, `cfg.render_frames` frames each) by `momentba_plugin.synth`, kept in
    out_dir/render_pool.npz (uint8 images, float32 depth) so a resumed run reuses it. Images grey
    float32 in [0, 1] in the returned views."""
    from momentba_plugin.frontend.image import to_grey_float32
    from momentba_plugin.geometry.camera import PinholeCamera

    cache = Path(out_dir) / "render_pool.npz" if out_dir is not None else None
    if cache is not None and cache.exists():
        with np.load(cache) as data:
            images, depth, T_wc, cam = data["images"], data["depth"], data["T_wc"], data["camera"]
    else:
        try:
            from momentba_plugin import synth
            names = list(synth.scene_names())
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"pair_fraction={cfg.pair_fraction} / render_fraction={cfg.render_fraction} need "
                              f"momentba_plugin.synth (render_sequence/scene_names): {exc}") from exc
        jobs = [(name, motion) for name in names for motion in (None, "aggressive")]
        images, depth, T_wc = [], [], []
        for name, motion in tqdm(jobs, desc="render training sequences", disable=not progress):
            seq = synth.render_sequence(name, cfg.render_frames, seed=cfg.seed, motion=motion)
            frames = [seq.render(i) for i in range(cfg.render_frames)]
            images.append(np.stack([f.image for f in frames]))  # uint8 grey, converted below
            depth.append(np.stack([f.depth for f in frames]).astype(np.float32))
            T_wc.append(seq.T_wc)
            c = seq.camera
        images, depth, T_wc = np.stack(images), np.stack(depth), np.stack(T_wc)
        cam = np.array([c.fx, c.fy, c.cx, c.cy, c.width, c.height], np.float64)
        if cache is not None:
            np.savez_compressed(cache, images=images, depth=depth, T_wc=T_wc, camera=cam)
    images = to_grey_float32(images.reshape(-1, images.shape[-1]), "synthetic renders").reshape(images.shape)
    camera = PinholeCamera(*cam[:4], int(cam[4]), int(cam[5]))
    sequences = [[View(images[s, k], depth[s, k], T_wc[s, k]) for k in range(images.shape[1])]
                 for s in range(images.shape[0])]
    return RenderPool(camera, sequences)


def make_batch(cfg: TrainConfig, step: int, draw_pair):
    """(pairs, prediction offsets (batch * points, 2) px) of step `step`, from the RNG (seed, step)."""
    rng = np.random.default_rng([cfg.seed, step])
    pairs = [draw_pair(rng) for _ in range(cfg.batch)]
    offsets = rng.uniform(-cfg.max_offset, cfg.max_offset, (cfg.batch * cfg.points, 2))
    return pairs, offsets


def batch_loss(model: Trainee, cfg: TrainConfig, pairs, offsets):
    """Loss and statistics of one batch (see the module docstring)."""
    h, w = cfg.crop
    images = torch.from_numpy(np.stack([p.image_a for p in pairs] + [p.image_b for p in pairs]))[:, None]
    score, desc = model.net(images)
    mh, mw = desc.shape[-2:]
    n_pairs = len(pairs)
    desc_flat = F.normalize(desc, dim=1).permute(0, 2, 3, 1).reshape(-1, desc.shape[1])
    score_flat = score.permute(0, 2, 3, 1).reshape(-1, 1)
    pa = np.concatenate([p.points_a for p in pairs])
    pb = np.concatenate([p.points_b for p in pairs])
    pair_id = np.repeat(np.arange(n_pairs), [len(p.points_a) for p in pairs])
    keep = (pb[:, 0] >= 2) & (pb[:, 0] <= w - 3) & (pb[:, 1] >= 2) & (pb[:, 1] <= h - 3)
    pa, pb, pair_id, offsets = pa[keep], pb[keep], pair_id[keep], offsets[keep]
    base_a = pair_id * mh * mw
    base_b = (pair_id + n_pairs) * mh * mw
    ref = sample_descriptors(desc_flat, pa, STRIDE, (mh, mw), base_a)
    win = make_windows(pb + offsets, cfg.radius, STRIDE, (mh, mw), (h, w), base_b)
    resp = correlate(desc_flat, ref, win)  # (N, S, S)
    tau = model.log_tau.exp()
    ce, logits = window_cross_entropy(resp, win.valid, pb - win.origin + cfg.radius, tau)
    size = 2 * cfg.radius + 1
    best = logits.argmax(1).numpy()
    found = np.c_[best % size, best // size] + win.origin - cfg.radius
    err = np.linalg.norm(found - pb, axis=1)
    reliable = torch.from_numpy((err <= 1.5).astype(np.float32))
    score_at = bilinear_sample(score_flat, pa, STRIDE, (mh, mw), base_a)[:, 0]
    bce = F.binary_cross_entropy_with_logits(score_at, reliable)
    tau_cov = model.log_tau_cov.exp()
    nll = moment_nll(resp / tau_cov, torch.from_numpy(win.valid), pb - win.origin + cfg.radius,
                     err <= cfg.nll_max_error_px,
                     sigma_w=model.log_sigma_w.exp() if cfg.learn_sigma_w else cfg.sigma_w,
                     eig_min=model.log_eig_min.exp() if cfg.learn_eig_min else cfg.eig_min, eig_max=cfg.eig_max) \
        if cfg.nll_weight > 0 else resp.new_zeros(())
    loss = ce + cfg.score_weight * bce + cfg.nll_weight * nll
    stats = {"loss": loss.item(), "ce": ce.item(), "bce": bce.item(), "nll": nll.item(), "tau": tau.item(),
             "acc1": float((err <= 1.0).mean()), "acc3": float((err <= 3.0).mean()), "tau_cov": tau_cov.item()}
    return loss, stats


#: window width standing for "no window" when sigma_w is learned and applied to the logits instead (px):
#: its factor exp(-d^2 / (2 sigma^2)) is above 1 - 1e-5 over a +-40 px map
_NO_WINDOW_PX = 1e4


def moment_nll(logits, valid, truth, inlier, *, sigma_w, eig_min, eig_max) -> torch.Tensor:
    """Mean Gaussian NLL 1/2 e^T Sigma^-1 e + 1/2 log det Sigma (the constant log 2 pi dropped) of the
    true positions `truth` (N, 2) map cells under (mu, Sigma) of the maps `logits` = C / tau (N, S, S)
    (mu the sub-pixel peak, Sigma the moment covariance, px^2, one map cell = one px), over the
    `inlier` (N,) bool tracks; differentiable in the logits (hence in the network and tau).

    sigma_w (px) and eig_min (px^2) are floats (the tracker's computation, `moment_covariance` as is)
    or 0-d tensors to learn: a tensor sigma_w enters as the log-window -|x - mu|^2 / (2 sigma_w^2)
    added to the logits (the same P as the window inside `moment_covariance`), a tensor eig_min as the
    eigenvalue floor applied after it (`spectral.clamp_eigenvalues` with a tensor bound)."""
    inlier = torch.from_numpy(np.asarray(inlier, bool))
    if not bool(inlier.any()):
        return logits.new_zeros(())
    z, ok = logits[inlier], valid[inlier]
    mu, _, _ = subpixel_peak(z, ok)
    if isinstance(sigma_w, torch.Tensor):
        size = z.shape[-1]
        d = torch.arange(size, dtype=z.dtype)
        d2 = (d[None, None, :] - mu[:, None, 0:1]) ** 2 + (d[None, :, None] - mu[:, 1:2, None]) ** 2
        z, sigma_w = z - d2 / (2.0 * sigma_w.to(z.dtype) ** 2), _NO_WINDOW_PX
    floor = eig_min
    if isinstance(eig_min, torch.Tensor):
        eig_min = min(1e-6, eig_max)
    Sigma = moment_covariance(z, mu, tau=1.0, sigma_w=sigma_w, eig_min=eig_min, eig_max=eig_max, valid=ok)
    if isinstance(floor, torch.Tensor):
        Sigma, _ = clamp_eigenvalues(Sigma, floor.to(Sigma.dtype), torch.tensor(float(eig_max), dtype=Sigma.dtype))
    e = torch.from_numpy(truth[inlier.numpy()]).to(z.dtype) - mu
    maha = (e[:, None, :] @ torch.linalg.solve(Sigma, e[:, :, None]))[:, 0, 0]
    return 0.5 * (maha + torch.logdet(Sigma)).mean()


def window_cross_entropy(resp, valid, truth, tau):
    """(mean cross-entropy, logits (N, S*S)) of softmax(resp / tau) over the valid cells of the
    response maps resp (N, S, S) against the true sub-pixel positions truth (N, 2) (map cells,
    `bilinear_target`); valid: (N, S, S) bool (numpy or torch). Differentiable in resp and tau."""
    valid = torch.as_tensor(valid)
    logits = (resp / tau).masked_fill(~valid, float("-inf")).flatten(1)
    target = torch.from_numpy(bilinear_target(truth, resp.shape[-1])).flatten(1)
    return -(target * torch.log_softmax(logits, dim=1).clamp_min(-1e4)).sum(1).mean(), logits


def bilinear_target(t, size):
    """(N, size, size) float32 target: the true sub-pixel position t (N, 2) spread on its 4 cells."""
    n = len(t)
    out = np.zeros((n, size, size), np.float32)
    i0 = np.clip(np.floor(t).astype(np.int64), 0, size - 2)
    f = np.clip(t - i0, 0, 1).astype(np.float32)
    rows = np.arange(n)
    out[rows, i0[:, 1], i0[:, 0]] = (1 - f[:, 0]) * (1 - f[:, 1])
    out[rows, i0[:, 1], i0[:, 0] + 1] = f[:, 0] * (1 - f[:, 1])
    out[rows, i0[:, 1] + 1, i0[:, 0]] = (1 - f[:, 0]) * f[:, 1]
    out[rows, i0[:, 1] + 1, i0[:, 0] + 1] = f[:, 0] * f[:, 1]
    return out


def train(cfg: TrainConfig, out_dir, *, resume=False, progress=True) -> Trainee:
    """Run (or resume) training into out_dir: checkpoint.pt every `checkpoint_every` steps,
    training_log.txt, and at the end descriptor_net.pt (+ descriptor_net.yaml, written by the caller
    after calibration). Returns the trained model."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = Trainee(cfg)
    opt = torch.optim.Adam(model.parameter_groups(cfg))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, [g["lr"] for g in opt.param_groups], total_steps=cfg.steps,
                                                pct_start=0.05)
    start, elapsed = 0, 0.0
    ckpt_path = out / CHECKPOINT
    if resume and ckpt_path.exists():
        ckpt = torch.load(ckpt_path, weights_only=False)
        if ckpt["config"] != asdict(cfg):
            raise ConfigError(f"{ckpt_path}: was made with a different config; resume with the same "
                              f"options or use a new --out")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        start, elapsed = ckpt["step"], ckpt["elapsed_s"]
        log.info("resumed %s at step %d", ckpt_path, start)
    elif resume:
        log.info("no checkpoint in %s, starting from scratch", out)
    log_file = open(out / LOG, "a" if start else "w")
    if not start:
        log_file.write(f"# momentba train descriptors; config: {asdict(cfg)}\n"
                       "# step loss ce bce nll tau acc1 acc3 tau_cov elapsed_s\n")
        log_file.flush()
    draw = pair_source(cfg, out, progress)
    t0 = time.perf_counter() - elapsed
    window = []
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, disable=not progress,
               desc="train descriptors")
    for step in bar:
        pairs, offsets = make_batch(cfg, step, draw)
        loss, stats = batch_loss(model, cfg, pairs, offsets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        window.append(stats)
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            mean = {k: np.mean([s[k] for s in window]) for k in window[0]}
            window = []
            line = " ".join(f"{mean[k]:.4f}" for k in ("loss", "ce", "bce", "nll", "tau", "acc1", "acc3", "tau_cov"))
            log_file.write(f"{done} {line} {time.perf_counter() - t0:.0f}\n")
            log_file.flush()
            bar.set_postfix(ce=f"{mean['ce']:.3f}", acc1=f"{mean['acc1']:.2f}")
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(),
                        "scheduler": sched.state_dict(), "step": done, "config": asdict(cfg),
                        "elapsed_s": time.perf_counter() - t0}, ckpt_path)
    log_file.close()
    torch.save(model.net.state_dict(), out / WEIGHTS)
    return model


def write_config(out_dir, cfg: TrainConfig, tau: float, extra: dict):
    """descriptor_net.yaml: network config, calibrated tau, training config and summary numbers."""
    doc = {"network": dict(cfg.network), "tau": float(tau), "stride": STRIDE,
           "training": {**asdict(cfg), "crop": list(cfg.crop)}, **extra}
    with open(Path(out_dir) / CONFIG, "w") as f:
        yaml.safe_dump(doc, f, sort_keys=False)
