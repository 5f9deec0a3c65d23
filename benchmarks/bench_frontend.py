"""Front-end speed (640x480 unless --size says otherwise) with 1000 keypoints, per stage, beside ORB and OpenCV LK.

    .venv/bin/python benchmarks/bench_frontend.py [--repeat 10] [--threads 1] [--previous] [--clock cpu]
        [--kernel-threads N ...] [--weights DIR ...] [--coarse-ambiguity K ...] [--size 1226x370]

A VO-like loop over a pair sequence: each frame is new (prepared once), the previous one is cached.
Stages of SimilarityTracker.track (tracker.last_timings): the new frame's pyramid and network
(learned) or patch norms (ncc) ("prepare"), coarse-level searches, final 41x41 correlation maps, covariance (moments), reverse
check, finish (validity gates, output arrays), and for learned the sub-pixel NCC refinement
("refine"); detection (score map + NMS + grid) is timed separately, as the VO runs it on keyframes
only. "full step" = the sum of those stages. Medians over --repeat frames. --previous adds, frame by
frame interleaved with the default rows, rows with the compiled correlation kernel off
(frontend/fastcorr.py: the numpy / torch correlations and ratio test that ran before it; the
covariance kernel stays on). --clock cpu times the calling thread's CPU time instead of the wall
clock. --weights adds learned rows with other weights folders (e.g. another architecture), and
--kernel-threads 1 2 rows with the correlation kernel on two threads (TrackerOptions.kernel_threads;
compare on the wall clock: --clock cpu counts the calling thread only), --coarse-ambiguity K rows
with the coarse levels' ambiguity covariance (TrackerOptions.coarse_ambiguity; in "coarse"), all
interleaved. Images: blurred-noise texture (so 1000 keypoints exist), shifted 3 px per frame, 640x480
unless --size gives another (1226x370: KITTI's).
Other jobs share the cores: the load average is printed before and after; compare rows of one run.
"""
from __future__ import annotations

import argparse
import os
import time
from contextlib import contextmanager
from types import SimpleNamespace

import cv2
import numpy as np
import torch

from momentba_plugin.frontend import fastcorr, make_frontend
from momentba_plugin.frontend import tracker as tracker_module

#: the timer of this script's own measurements (--clock)
clock = time.perf_counter
STAGES = ("prepare", "coarse", "correlation", "covariance", "fb", "refine", "finish")


def frames(n, h=480, w=640, seed=0):
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.standard_normal((h + 3 * n + 8, w + 3 * n + 8)).astype(np.float32), (0, 0), 2.0)
    big = np.clip(128 + big * (40 / big.std()), 0, 255).astype(np.uint8)
    return [big[3 * k:3 * k + h, 3 * k:3 * k + w].copy() for k in range(n)]


@contextmanager
def correlation_kernel(on: bool):
    """The compiled correlation kernel on (as configured) or off (the numpy / torch code) inside the block."""
    real = fastcorr.available
    if not on:
        fastcorr.available = lambda *args, **kwargs: False
    try:
        yield
    finally:
        fastcorr.available = real


def bench_similarity(kind, imgs, kps, threads, variants):
    """Per-stage medians (ms) for each variant, frames interleaved. variants: {label: (correlation
    kernel on, extra tracker options such as weights=DIR)}."""
    trackers = {v: make_frontend(kind, len(kps), threads=threads, **extra) for v, (_, extra) in variants.items()}
    rows = {v: {s: [] for s in STAGES} for v in variants}
    det = {v: [] for v in variants}
    for v, t in trackers.items():
        with correlation_kernel(variants[v][0]):
            t.track(imgs[0], imgs[1], kps)  # warm-up
    for prev, cur in zip(imgs[1:], imgs[2:]):
        for v, t in trackers.items():
            with correlation_kernel(variants[v][0]):
                t.track(prev, cur, kps)
                for s in STAGES:
                    rows[v][s].append(t.last_timings.get(s, 0.0))
                t0 = clock()
                t.detect(cur)
                det[v].append(clock() - t0)
    out = {}
    for v in variants:
        med = {s: 1e3 * np.median(x) for s, x in rows[v].items()}
        med["full"] = 1e3 * np.median(np.sum([rows[v][s] for s in STAGES], axis=0))
        med["detect"] = 1e3 * np.median(det[v])
        out[v] = med
    return out


def bench_classic(kind, imgs, n):
    t = make_frontend(kind, n)
    kps = t.detect(imgs[0])
    t.track(imgs[0], imgs[1], kps)
    step, det = [], []
    for prev, cur in zip(imgs[1:], imgs[2:]):
        t0 = clock()
        kps = t.detect(prev.copy() if kind == "orb" else prev)  # a copy: ORB caches features per image
        t1 = clock()
        t.track(prev, cur, kps)
        t2 = clock()
        det.append(t1 - t0)
        step.append(t2 - t1)  # ORB's track detects + describes the new frame and matches
    return {"detect": 1e3 * np.median(det), "full": 1e3 * np.median(step), "n": len(kps)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--features", type=int, default=1000)
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="wall: elapsed time; cpu: the calling thread's CPU time (what a step costs on a core of its "
                        "own, without the waits for other processes; meaningful with --threads 1)")
    p.add_argument("--previous", action="store_true",
                   help="also rows with the compiled correlation kernel off (interleaved frame by frame)")
    p.add_argument("--kernel-threads", nargs="+", type=int, default=[1], metavar="N",
                   help="threads of the compiled correlation kernel (TrackerOptions.kernel_threads): the first for "
                        "every row, each further one adds rows (interleaved frame by frame)")
    p.add_argument("--weights", nargs="+", default=[], metavar="DIR",
                   help="also learned rows with these weights folders (interleaved frame by frame)")
    p.add_argument("--coarse-ambiguity", nargs="+", type=float, default=[], metavar="K",
                   help="also rows with TrackerOptions.coarse_ambiguity K (interleaved frame by frame)")
    p.add_argument("--size", default="640x480", metavar="WxH", help="image size (px)")
    args = p.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        p.error(f"--size: expected WIDTHxHEIGHT (e.g. 1226x370), got {args.size!r}")
    if min(width, height) < 64:
        p.error(f"--size: expected both sides >= 64 px, got {args.size!r}")
    torch.set_num_threads(args.threads)
    if args.clock == "cpu":  # the tracker's stage timer and this script's timers read the thread's CPU time
        global clock
        clock = time.thread_time
        tracker_module.time = SimpleNamespace(perf_counter=time.thread_time)
    imgs = frames(args.repeat + 2, height, width)
    kps = make_frontend("ncc", args.features).detect(imgs[0])
    print(f"{width}x{height}, {len(kps)} keypoints, torch threads {args.threads}, medians of {args.repeat} frames (ms); "
          f"{args.clock} clock; correlation kernel {fastcorr.instance() or 'off'}; "
          f"load average {os.getloadavg()[0]:.2f}\n")
    print("| front-end | network/pyramid | coarse | correlation | covariance | fb check | refine | finish | full step "
          "| detection |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    base = {"kernel_threads": args.kernel_threads[0]}
    for kind in ("learned", "ncc"):
        variants = {kind: (True, base)}
        if args.previous:
            variants[f"{kind}, correlation kernel off"] = (False, base)
        variants.update({f"{kind}, kernel threads {k}": (True, {"kernel_threads": k}) for k in args.kernel_threads[1:]})
        variants.update({f"{kind}, coarse ambiguity {k:g}": (True, {**base, "coarse_ambiguity": k})
                         for k in args.coarse_ambiguity})
        if kind == "learned":
            variants.update({f"learned, weights {w}": (True, {**base, "weights": w}) for w in args.weights})
        for name, m in bench_similarity(kind, imgs, kps, args.threads, variants).items():
            print(f"| {name} | {m['prepare']:.1f} | {m['coarse']:.1f} | {m['correlation']:.1f} | {m['covariance']:.1f} "
                  f"| {m['fb']:.1f} | {m['refine']:.1f} | {m['finish']:.1f} | **{m['full']:.1f}** "
                  f"| {m['detect']:.1f} |",
                  flush=True)
    for kind in ("orb", "lk"):
        m = bench_classic(kind, imgs, args.features)
        print(f"| {kind} ({m['n']} kps) | - | - | - | - | - | - | - | **{m['full']:.1f}** | {m['detect']:.1f} |",
              flush=True)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    print("\nfull step: learned/ncc = the new frame's pyramid + network or patch norms, all searches, covariance, reverse check, finish;"
          " orb = detect + describe + match; lk = forward + backward LK.")


if __name__ == "__main__":
    main()
