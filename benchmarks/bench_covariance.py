"""Speed of the covariance step (and of the NCC response maps that feed it), float32, CPU.

    .venv/bin/python benchmarks/bench_covariance.py [--threads 2] [--repeats 7] [--profile]

Prints a markdown table: per call the best of `repeats` timings (each the mean of a few calls),
and covariances per second. Target (issue 4): >= 1e6 covariances/s for 41x41 maps (1000 in <= 1 ms).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from momentba_plugin.covariance import covariance_from_response, moment_covariance
from momentba_plugin.frontend.ncc_response import ncc_response_maps

OPTS = dict(tau=0.02, sigma_w=15.0, eig_min=0.01, eig_max=100.0)


def best_time(fn, repeats: int, inner: int) -> float:
    """Best over `repeats` of the mean time of `inner` calls, seconds."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return best


def synthetic_responses(n: int, size: int = 41, seed: int = 0) -> torch.Tensor:
    """NCC-like maps in [-1, 1]: an anisotropic peak plus noise."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
    c = (size - 1) / 2 + 4 * (torch.rand(n, 2, generator=g) - 0.5)
    a = 0.02 + 0.3 * torch.rand(n, 1, 1, generator=g)
    d2 = a * (x - c[:, 0, None, None]) ** 2 + 0.05 * (y - c[:, 1, None, None]) ** 2
    return (torch.exp(-d2) * 1.4 - 0.4 + 0.05 * torch.randn(n, size, size, generator=g)).clamp(-1, 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--profile", action="store_true", help="torch profiler table of the full step, N=1000")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    with torch.inference_mode():
        for n in (1000, 10000):
            C = synthetic_responses(n)
            mu = torch.full((n, 2), 20.0) + torch.rand(n, 2) - 0.5
            inner = max(1, 20000 // n)
            t = best_time(lambda: moment_covariance(C, mu, **OPTS), args.repeats, inner)
            rows.append(("moment_covariance (given mu)", n, t))
            t = best_time(lambda: covariance_from_response(C, **OPTS), args.repeats, inner)
            rows.append(("covariance_from_response (argmax + sub-pixel + moments)", n, t))
            valid = torch.ones_like(C, dtype=torch.bool)
            valid[:, :, :5] = False
            t = best_time(lambda: covariance_from_response(C, valid=valid, **OPTS), args.repeats, inner)
            rows.append(("covariance_from_response with a border mask", n, t))

        rng = np.random.default_rng(0)
        ref = (rng.uniform(0, 255, (480, 640))).astype(np.float32)
        ref = np.ascontiguousarray(ref)
        cur = np.roll(ref, (2, 3), axis=(0, 1))
        pts = rng.uniform(40, 600, (1000, 2)).astype(np.float32)
        pts[:, 1] = rng.uniform(40, 440, 1000)
        t = best_time(lambda: ncc_response_maps(ref, cur, pts + 0.3, pts + 1.0), max(3, args.repeats // 2), 1)
        rows.append(("ncc_response_maps (9x9 patch, 41x41 map, 640x480)", 1000, t))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, inference mode\n")
    print("| step | N | time per call (ms) | per match (us) | matches / s |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, n, t in rows:
        print(f"| {name} | {n} | {t * 1e3:.3f} | {t / n * 1e6:.3f} | {n / t:.3g} |")

    if args.profile:
        C = synthetic_responses(1000)
        with torch.inference_mode(), torch.profiler.profile() as prof:
            for _ in range(20):
                covariance_from_response(C, **OPTS)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
