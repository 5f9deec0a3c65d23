"""Front-end speed at 640x480 with 1000 keypoints, per stage, beside ORB and OpenCV LK.

    .venv/bin/python benchmarks/bench_frontend.py [--repeat 10] [--threads 1]

A VO-like loop over a pair sequence: each frame is new (prepared once), the previous one is cached.
Stages of SimilarityTracker.track (tracker.last_timings): the new frame's pyramid and network
(learned) or patch norms (ncc) ("prepare"), coarse-level searches, final 41x41 correlation maps, covariance (moments), reverse
check, finish (validity gates, output arrays); detection (score map + NMS + grid) is timed
separately, as the VO runs it on keyframes only. "full step" = the sum of those stages. Medians over
--repeat frames. Images: blurred-noise texture (so 1000 keypoints exist), shifted 3 px per frame.
Other jobs share the cores: the load average is printed before and after; compare rows of one run.
"""
from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np
import torch

from momentba_plugin.frontend import make_frontend

STAGES = ("prepare", "coarse", "correlation", "covariance", "fb", "finish")


def frames(n, h=480, w=640, seed=0):
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.standard_normal((h + 3 * n + 8, w + 3 * n + 8)).astype(np.float32), (0, 0), 2.0)
    big = np.clip(128 + big * (40 / big.std()), 0, 255).astype(np.uint8)
    return [big[3 * k:3 * k + h, 3 * k:3 * k + w].copy() for k in range(n)]


def bench_similarity(kind, imgs, kps, threads):
    t = make_frontend(kind, len(kps), threads=threads)
    t.track(imgs[0], imgs[1], kps)  # warm-up
    rows = {s: [] for s in STAGES}
    det = []
    for prev, cur in zip(imgs[1:], imgs[2:]):
        t.track(prev, cur, kps)
        for s in STAGES:
            rows[s].append(t.last_timings.get(s, 0.0))
        t0 = time.perf_counter()
        t.detect(cur)
        det.append(time.perf_counter() - t0)
    med = {s: 1e3 * np.median(v) for s, v in rows.items()}
    med["full"] = 1e3 * np.median(np.sum([rows[s] for s in STAGES], axis=0))
    med["detect"] = 1e3 * np.median(det)
    return med


def bench_classic(kind, imgs, n):
    t = make_frontend(kind, n)
    kps = t.detect(imgs[0])
    t.track(imgs[0], imgs[1], kps)
    step, det = [], []
    for prev, cur in zip(imgs[1:], imgs[2:]):
        t0 = time.perf_counter()
        kps = t.detect(prev.copy() if kind == "orb" else prev)  # a copy: ORB caches features per image
        t1 = time.perf_counter()
        t.track(prev, cur, kps)
        t2 = time.perf_counter()
        det.append(t1 - t0)
        step.append(t2 - t1)  # ORB's track detects + describes the new frame and matches
    return {"detect": 1e3 * np.median(det), "full": 1e3 * np.median(step), "n": len(kps)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--features", type=int, default=1000)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    imgs = frames(args.repeat + 2)
    kps = make_frontend("ncc", args.features).detect(imgs[0])
    print(f"640x480, {len(kps)} keypoints, torch threads {args.threads}, medians of {args.repeat} frames (ms); "
          f"load average {os.getloadavg()[0]:.2f}\n")
    print("| front-end | network/pyramid | coarse | correlation | covariance | fb check | finish | full step | detection |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for kind in ("learned", "ncc"):
        m = bench_similarity(kind, imgs, kps, args.threads)
        print(f"| {kind} | {m['prepare']:.1f} | {m['coarse']:.1f} | {m['correlation']:.1f} | {m['covariance']:.1f} "
              f"| {m['fb']:.1f} | {m['finish']:.1f} | **{m['full']:.1f}** | {m['detect']:.1f} |", flush=True)
    for kind in ("orb", "lk"):
        m = bench_classic(kind, imgs, args.features)
        print(f"| {kind} ({m['n']} kps) | - | - | - | - | - | - | **{m['full']:.1f}** | {m['detect']:.1f} |", flush=True)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    print("\nfull step: learned/ncc = the new frame's pyramid + network or patch norms, all searches, covariance, reverse check, finish;"
          " orb = detect + describe + match; lk = forward + backward LK.")


if __name__ == "__main__":
    main()
