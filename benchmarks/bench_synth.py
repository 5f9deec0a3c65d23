"""Frames per second of the synthetic renderer (`momentba_plugin.synth`).

Prints, per scene and setting, wall-clock frames/s and CPU-time frames/s (CPU seconds of this
process; on a shared machine wall time also counts other processes' load). Texture generation
is done before timing (it happens once per scene and seed).

    .venv/bin/python benchmarks/bench_synth.py [--frames 30] [--scenes room hospital] [--blur 4] [--threads 1]

With --threads 1 everything runs on one core, so CPU fps is what one idle core delivers.
"""
from __future__ import annotations

import argparse
import os
import time

from momentba_plugin.synth import render_sequence, scene_names


def measure(scene: str, frames: int, blur: int, rgb: bool, width: int, height: int):
    seq = render_sequence(scene, frames, blur=blur, rgb=rgb, width=width, height=height)
    seq.render(0)  # textures and atlas built here, outside the timing
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(frames):
        seq.render(i)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return frames / wall, frames / cpu


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--scenes", nargs="*", default=scene_names())
    p.add_argument("--blur", type=int, default=4, help="sub-frame samples of the blurred setting")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--threads", type=int, default=0, help="cv2 threads (0: OpenCV's default)")
    args = p.parse_args(argv)
    if args.threads:
        import cv2

        cv2.setNumThreads(args.threads)
    settings = [("grey", 0, False), (f"grey blur={args.blur}", args.blur, False), ("rgb", 0, True)]
    print(f"{args.width}x{args.height}, {args.frames} frames per cell, {os.cpu_count()} cores, "
          f"cv2 threads {args.threads or 'default'}, load average {os.getloadavg()[0]:.1f}")
    print(f"{'scene':<10} " + " ".join(f"{name:>24}" for name, _, _ in settings))
    print(f"{'':<10} " + " ".join(f"{'wall fps / cpu fps':>24}" for _ in settings))
    for scene in args.scenes:
        cells = []
        for _, blur, rgb in settings:
            wall, cpu = measure(scene, args.frames, blur, rgb, args.width, args.height)
            cells.append(f"{wall:>11.1f} / {cpu:<10.1f}")
        print(f"{scene:<10} " + " ".join(f"{c:>24}" for c in cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
