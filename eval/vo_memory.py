"""Memory of a long VO run: 5000 frames of the geometric oracle world (no images, so only the host's
own state grows), measured every 500 frames: the map's arrays (bytes), Python heap (tracemalloc)
and the process RSS. A bounded host shows flat map bytes and heap; only the trajectory (one 4x4
pose per frame, 128 bytes) grows.

    python eval/vo_memory.py [--frames 5000] [--every 500]
"""
from __future__ import annotations

import argparse
import sys
import time
import tracemalloc

from momentba_plugin.vo import VisualOdometry, config_from_dict
from momentba_plugin.vo.simulation import GeometricWorld, OracleTracker, geometric_sequence


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--every", type=int, default=500)
    args = ap.parse_args(argv)
    world = GeometricWorld(args.frames, seed=0, n_points=20000)
    seq = geometric_sequence(world)
    vo = VisualOdometry(seq.camera, config_from_dict({"frontend": {"num_features": 300}}), tracker=OracleTracker(world))
    tracemalloc.start()
    t0 = time.perf_counter()
    print("| frame | tracked | keyframes in map | map points | map MiB | heap MiB (tracemalloc) | RSS MiB | s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for i in range(args.frames):
        vo.process(seq[i])
        vo.pop_poses()
        vo.pop_keyframes()
        if (i + 1) % args.every == 0:
            heap, _ = tracemalloc.get_traced_memory()
            print(f"| {i + 1} | {len(vo.frame_indices)} | {len(vo.map.keyframes)} | {len(vo.map.points)} | "
                  f"{vo.map.nbytes() / 2**20:.2f} | {heap / 2**20:.1f} | {rss_mib():.0f} | "
                  f"{time.perf_counter() - t0:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
