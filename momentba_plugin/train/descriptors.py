"""Self-supervised training of the learned tracker's network (`momentba train descriptors`).

Each step draws a batch of pairs with exact correspondences (homographic + photometric warps of
procedural images and of synthetic renders, and render pairs with depth + poses when
`render_fraction` > 0), computes, for every reference point, the response over a (2R+1)^2 window
around a perturbed prediction exactly as the tracker does (`frontend.correlation`), and minimises

    L = CE(softmax(C / tau_train), bilinear one-hot at the true position)   (descriptors)
      + score_weight * BCE(score, [argmax within 1.5 px of the truth])      (score head = reliability)

tau_train is learned (log-parameterised). Data for step k come from an RNG seeded with (seed, k), so a
resumed run draws the same batches as an uninterrupted one.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import yaml
from tqdm import tqdm

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.correlation import bilinear_sample, correlate, make_windows, sample_descriptors
from momentba_plugin.frontend.network import STRIDE, DescriptorNet, NetworkConfig
from momentba_plugin.train.pairs import homography_pair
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
    error simulated around the truth (px); render_fraction: share of pairs from synthetic renders."""

    steps: int = 3000
    seed: int = 0
    batch: int = 6
    points: int = 96
    crop: tuple = (128, 192)
    radius: int = 20
    max_offset: float = 6.0
    lr: float = 2e-3
    tau_init: float = 0.05
    score_weight: float = 0.2
    render_fraction: float = 0.5
    checkpoint_every: int = 250
    log_every: int = 50
    threads: int = 1  # 1 is faster than 2 while other jobs share the two cores
    network: dict = field(default_factory=lambda: NetworkConfig().to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"training config: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        cfg = cls(**d)
        cfg.crop = tuple(cfg.crop)
        return cfg


class Trainee(torch.nn.Module):
    """The network plus the learned training temperature."""

    def __init__(self, cfg: TrainConfig):
        super().__init__()
        self.net = DescriptorNet(NetworkConfig(**cfg.network))
        self.log_tau = torch.nn.Parameter(torch.tensor(float(np.log(cfg.tau_init))))


def pair_source(cfg: TrainConfig, out_dir=None, progress=False):
    """Function rng -> source image for homography pairs (procedural, or a crop of a synthetic render)."""
    renders = render_pool(cfg, out_dir, progress) if cfg.render_fraction > 0 else []
    h, w = cfg.crop

    def draw(rng):
        if renders and rng.uniform() < cfg.render_fraction:
            img = renders[int(rng.integers(len(renders)))]
            y0 = int(rng.integers(0, img.shape[0] - h - 64 + 1))
            x0 = int(rng.integers(0, img.shape[1] - w - 64 + 1))
            return img[y0:y0 + h + 64, x0:x0 + w + 64]
        return procedural_image(rng, h + 64, w + 64)

    return draw


def render_pool(cfg: TrainConfig, out_dir=None, progress=False) -> list:
    """Grey float32 renders of every synthetic scene (frames 0 and 4 of seed `cfg.seed`), rendered
    once by `momentba_plugin.synth` and kept in out_dir/render_pool.npz so a resumed run reuses them."""
    cache = Path(out_dir) / "render_pool.npz" if out_dir is not None else None
    if cache is not None and cache.exists():
        with np.load(cache) as data:
            return [data[k] for k in sorted(data.files)]
    try:
        from momentba_plugin import synth
        names = list(synth.scene_names())
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"render_fraction={cfg.render_fraction} needs momentba_plugin.synth "
                          f"(render_sequence/scene_names): {exc}") from exc
    from momentba_plugin.frontend.image import to_grey_float32

    jobs = [(name, i) for name in names for i in (0, 4)]
    pool = []
    for name, i in tqdm(jobs, desc="render training sources", disable=not progress):
        seq = synth.render_sequence(name, 5, seed=cfg.seed)
        pool.append(to_grey_float32(seq.render(i).image, f"synthetic render {name}:{i}"))
    if cache is not None:
        np.savez_compressed(cache, **{f"{k:03d}": img for k, img in enumerate(pool)})
    return pool


def make_batch(cfg: TrainConfig, step: int, draw_source):
    rng = np.random.default_rng([cfg.seed, step])
    pairs = [homography_pair(rng, draw_source(rng), cfg.crop, cfg.points) for _ in range(cfg.batch)]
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
    logits = (resp / tau).masked_fill(torch.from_numpy(~win.valid), float("-inf")).flatten(1)
    target = torch.from_numpy(_bilinear_target(pb - win.origin + cfg.radius, 2 * cfg.radius + 1)).flatten(1)
    ce = -(target * torch.log_softmax(logits, dim=1).clamp_min(-1e4)).sum(1).mean()
    size = 2 * cfg.radius + 1
    best = logits.argmax(1).numpy()
    found = np.c_[best % size, best // size] + win.origin - cfg.radius
    err = np.linalg.norm(found - pb, axis=1)
    reliable = torch.from_numpy((err <= 1.5).astype(np.float32))
    score_at = bilinear_sample(score_flat, pa, STRIDE, (mh, mw), base_a)[:, 0]
    bce = F.binary_cross_entropy_with_logits(score_at, reliable)
    loss = ce + cfg.score_weight * bce
    stats = {"loss": loss.item(), "ce": ce.item(), "bce": bce.item(), "tau": tau.item(),
             "acc1": float((err <= 1.0).mean()), "acc3": float((err <= 3.0).mean())}
    return loss, stats


def _bilinear_target(t, size):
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
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps, pct_start=0.05)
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
                       "# step loss ce bce tau acc1 acc3 elapsed_s\n")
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
            line = " ".join(f"{mean[k]:.4f}" for k in ("loss", "ce", "bce", "tau", "acc1", "acc3"))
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
