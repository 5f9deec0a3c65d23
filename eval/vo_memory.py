"""Memory and per-frame time of a long VO run, in blocks of frames: the map's arrays (bytes), the
process RSS, the host's time per frame in the block (median and 95th percentile of `process`, ms),
and with --heap the Python heap (tracemalloc, which slows the run). A bounded host shows flat map
bytes, RSS and time per frame; only the trajectory (one 4x4 pose per frame, 128 bytes) grows.
--malloc-trim asks glibc to return its free memory to the system (`frontend.memory.release_freed_memory`,
malloc_trim(0)) before each RSS reading and adds the RSS before the trim and the trim's time as
columns: RSS that a trim gives back was freed but kept by the allocator, not held by the program.

    python eval/vo_memory.py [--frames 5000] [--every 500] [--heap]
        the geometric oracle world (no images, so only the host's own state grows), heap on
    python eval/vo_memory.py --sequence synthetic:room:5000:0 --frontend ncc [--features 300]
        a rendered sequence with a real tracker; rendering and image loading are not timed
    python eval/vo_memory.py --sequence ... --prepare-ahead 1
        frames rendered and prepared ahead on background threads, as the runner does
        (vo/frame_source.py, frontend.prepare_ahead); the time per frame is then the main thread's,
        its wait for the next frame (rendering included) counted

Each frame's pose and keyframes are taken from the host as the runner does (`pop_poses`,
`pop_keyframes`), so the host holds no output of its own.
"""
from __future__ import annotations

import argparse
import sys
import time
import tracemalloc

import numpy as np

from momentba_plugin.frontend.memory import release_freed_memory
from momentba_plugin.vo import VisualOdometry, config_from_dict
from momentba_plugin.vo.frame_source import FrameSource


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def build(args):
    """(sequence, VisualOdometry) for the oracle world or a `load_sequence` spec or path."""
    config = {"frontend": {"num_features": args.features}}
    if args.sequence is None:
        from momentba_plugin.vo.simulation import GeometricWorld, OracleTracker, geometric_sequence

        world = GeometricWorld(args.frames, seed=0, n_points=20000)
        seq = geometric_sequence(world)
        return seq, VisualOdometry(seq.camera, config_from_dict(config), tracker=OracleTracker(world))
    from momentba_plugin.io import load_sequence

    seq = load_sequence(args.sequence)
    config["frontend"]["kind"] = args.frontend
    return seq, VisualOdometry(seq.camera, config_from_dict(config))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000, help="frames to run (at most the sequence's)")
    ap.add_argument("--every", type=int, default=500, help="frames per block (one table row each)")
    ap.add_argument("--sequence", default=None, help="a sequence spec or folder; default: the oracle world")
    ap.add_argument("--frontend", default="ncc", choices=("ncc", "learned", "orb", "lk"),
                    help="the tracker with --sequence")
    ap.add_argument("--features", type=int, default=300)
    ap.add_argument("--heap", action="store_true", help="trace the Python heap (default on for the oracle world)")
    ap.add_argument("--prepare-ahead", type=int, default=0,
                    help="frames rendered and prepared ahead on as many threads (0: in line, not timed)")
    ap.add_argument("--malloc-trim", action="store_true",
                    help="glibc malloc_trim(0) before each RSS reading (the RSS before it as a column too)")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.every < 1:
        ap.error(f"--frames and --every must be >= 1, got {args.frames} and {args.every}")
    seq, vo = build(args)
    heap = args.heap or args.sequence is None
    if heap:
        tracemalloc.start()
    trim = args.malloc_trim
    print("| frames | tracked | keyframes in map | map points | map MiB |" + (" RSS MiB before trim | trim ms |" if trim else "")
          + " RSS MiB | ms/frame median | ms/frame p95 |" + (" heap MiB (tracemalloc) |" if heap else ""))
    print("| --- " * (8 + heap + 2 * trim) + "|")
    times = []
    count = min(args.frames, len(seq))
    with FrameSource(seq, count, vo.prepare, args.prepare_ahead) as frames:
        for item in frames:
            i = item.index
            if item.error is not None:
                raise SystemExit(f"frame {i}: {item.error}")
            t0 = time.perf_counter()
            vo.process(item.frame)
            times.append(item.wait_s + time.perf_counter() - t0)
            vo.pop_poses()
            vo.pop_keyframes()
            if len(times) == args.every or i + 1 == count:
                ms = 1000.0 * np.array(times)
                row = (f"| {i + 1} | {len(vo.frame_indices)} | {len(vo.map.keyframes)} | {len(vo.map.points)} | "
                       f"{vo.map.nbytes() / 2**20:.2f} |")
                if trim:
                    before, t_trim = rss_mib(), time.perf_counter()
                    release_freed_memory()
                    row += f" {before:.0f} | {1000.0 * (time.perf_counter() - t_trim):.1f} |"
                row += f" {rss_mib():.0f} | {np.median(ms):.1f} | {np.percentile(ms, 95):.1f} |"
                if heap:
                    row += f" {tracemalloc.get_traced_memory()[0] / 2**20:.1f} |"
                print(row, flush=True)
                times = []
    vo.finish()
    return 0


if __name__ == "__main__":
    sys.exit(main())
