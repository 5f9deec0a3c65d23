"""Speed of the covariance step (and of the NCC response maps that feed it), float32, CPU.

    .venv/bin/python benchmarks/bench_covariance.py [--threads 2] [--repeats 7] [--keep-heap] [--breakdown] [--profile]

Prints the machine load (`os.getloadavg`) and two markdown tables. The first sets the compiled fast
path (covariance/_fastpeaks.c) against the torch path (MOMENTBA_NO_FASTPATH=1) for the full step
on NCC maps: 1000 and 10000 maps, without and with the border mask, 1 and 2 threads, the two
timed alternately in the same run (best and median of `repeats`). The second: per call the best of `repeats`
timings (each the mean of a few calls) and the median, and covariances per second (the default
path: the fast one where it is built); two kinds of
41x41 maps: smooth synthetic peaks (values >= -0.4) and NCC maps of a white-noise image pair (values
down to -1, so exp(C/tau) reaches the subnormal range without the logit floor). --breakdown times
each stage of the full step on its own (N = 1000), to show where the time goes. --keep-heap applies
what SimilarityTracker.track does once per process (`frontend.memory.keep_freed_memory`: freed
blocks stay in the heap, so new buffers do not page-fault), to time the step as the tracker runs it. Target (issue 4):
>= 1e6 covariances/s for 41x41 maps (1000 in <= 1 ms).
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from momentba_plugin.covariance import clamp_eigenvalues, covariance_from_response, fastpath, moment_covariance
from momentba_plugin.covariance.model import locate_peaks, make_covariance
from momentba_plugin.covariance.moments import flat_maps, kernel_params, logit_floor, window_basis
from momentba_plugin.covariance.peak import argmax_2d, subpixel_offset
from momentba_plugin.frontend.ncc_response import ncc_response_maps

OPTS = dict(tau=0.02, sigma_w=15.0, eig_min=0.01, eig_max=100.0)


def timings(fn, repeats: int, inner: int) -> tuple[float, float]:
    """(best, median) over `repeats` of the mean time of `inner` calls, seconds."""
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        ts.append((time.perf_counter() - t0) / inner)
    return min(ts), float(np.median(ts))


def paired_timings(fns, repeats: int, inner: int) -> list[tuple[float, float]]:
    """(best, median) of `repeats` mean-of-`inner` timings (s) of each of fns, timed in turn within
    each repeat (so that a change in machine load hits all of them alike)."""
    for fn in fns:
        fn()
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            for _ in range(inner):
                fn()
            ts[k].append((time.perf_counter() - t0) / inner)
    return [(min(t), float(np.median(t))) for t in ts]


def with_path(fast: bool, fn):
    """fn run on the fast path (fast) or on the torch path (MOMENTBA_NO_FASTPATH=1)."""

    def run():
        old = os.environ.get(fastpath.ENV_DISABLE)
        os.environ[fastpath.ENV_DISABLE] = "0" if fast else "1"
        try:
            return fn()
        finally:
            if old is None:
                del os.environ[fastpath.ENV_DISABLE]
            else:
                os.environ[fastpath.ENV_DISABLE] = old

    return run


def fast_vs_torch(repeats: int) -> list[tuple]:
    """(N, masked share or None, threads, torch (best, median) s, fast (best, median) s) of
    covariance_from_response on NCC maps."""
    rows = []
    threads_before = torch.get_num_threads()
    with torch.inference_mode():
        for n in (1000, 10000):
            C, valid, _ = ncc_maps(n)
            inner = max(1, 20000 // n)
            for mask in (None, valid):
                for threads in (1, 2):
                    torch.set_num_threads(threads)
                    step = lambda: covariance_from_response(C, valid=mask, **OPTS)  # noqa: E731
                    t_torch, t_fast = paired_timings([with_path(False, step), with_path(True, step)], repeats, inner)
                    share = None if mask is None else 1 - float(mask.float().mean())
                    rows.append((n, share, threads, t_torch, t_fast))
    torch.set_num_threads(threads_before)
    return rows


def synthetic_responses(n: int, size: int = 41, seed: int = 0) -> torch.Tensor:
    """NCC-like maps in [-1, 1]: an anisotropic peak plus noise."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
    c = (size - 1) / 2 + 4 * (torch.rand(n, 2, generator=g) - 0.5)
    a = 0.02 + 0.3 * torch.rand(n, 1, 1, generator=g)
    d2 = a * (x - c[:, 0, None, None]) ** 2 + 0.05 * (y - c[:, 1, None, None]) ** 2
    return (torch.exp(-d2) * 1.4 - 0.4 + 0.05 * torch.randn(n, size, size, generator=g)).clamp(-1, 1)


def noise_pair(seed: int = 0):
    """A 640x480 white-noise image (blurred a little) and a copy shifted by (3, 2) px."""
    import cv2

    rng = np.random.default_rng(seed)
    ref = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 1.0)
    return ref, np.roll(ref, (2, 3), axis=(0, 1))


def ncc_maps(n: int, seed: int = 0):
    """(response, valid, points) of n keypoints of `noise_pair`, 9x9 patches, 41x41 maps, some at the border."""
    ref, cur = noise_pair(seed)
    rng = np.random.default_rng(seed)
    pts = np.stack([rng.uniform(8, 632, n), rng.uniform(8, 472, n)], 1)
    response, valid = ncc_response_maps(ref, cur, pts, pts, 4, 20)
    return response, valid, pts


def breakdown(C: torch.Tensor, repeats: int) -> list[tuple[str, float, float]]:
    """Per-stage timings of the full step on maps C (N, H, W) (no mask)."""
    N, H, W = C.shape
    inv_tau = 1.0 / OPTS["tau"]
    idx, peak = argmax_2d(C)
    peaks = locate_peaks(C)
    logits = torch.add((peak * -inv_tau)[:, None, None], C, alpha=inv_tau)
    buf = torch.empty_like(C)
    E = logits.clamp(min=logit_floor(C.dtype)).exp()
    B, _ = window_basis(peaks.mu, (W, H), 1.0, 1.0 / (2 * OPTS["sigma_w"] ** 2))
    By, Bx = B[:, 1, :, :H], B[:, 0, :, :W]
    T = torch.bmm(By, E)
    raw = torch.bmm(torch.bmm(By, E), Bx.transpose(1, 2))[:, 1:, 1:]
    model = make_covariance(**OPTS)
    stages = [
        ("argmax (numpy, one pass) + peak value", lambda: argmax_2d(C)),
        ("sub-pixel quadratic fit (3x3 gather, small ops)", lambda: subpixel_offset(C, idx)),
        ("scale + shift, torch.add(alpha) -> new buffer", lambda: torch.add((peak * -inv_tau)[:, None, None], C, alpha=inv_tau, out=buf)),
        ("logit floor, clamp_ in place", lambda: buf.copy_(logits).clamp_(min=logit_floor(C.dtype))),
        ("  (the copy_ inside the line above)", lambda: buf.copy_(logits)),
        ("exp_ in place", lambda: buf.copy_(logits).clamp_(min=-60.0).exp_()),
        ("window basis (N, 2, 3, 41)", lambda: window_basis(peaks.mu, (W, H), 1.0, 1.0 / 450)),
        ("bmm B_y @ E  (N, 3, 41) x (N, 41, 41)", lambda: torch.bmm(By, E)),
        ("bmm T @ B_x^T (N, 3, 41) x (N, 41, 3)", lambda: torch.bmm(T, Bx.transpose(1, 2))),
        ("flat probe", lambda: flat_maps(C, peak, None, OPTS["tau"])),
        ("eigenvalue clamp (closed form, small ops)", lambda: clamp_eigenvalues(raw, 0.01, 100.0)),
        ("locate_peaks total", lambda: locate_peaks(C)),
        ("covariance_at total (given peaks)", lambda: model.covariance_at(peaks)),
        ("covariance_from_response total", lambda: covariance_from_response(C, **OPTS)),
    ]
    if fastpath.built():
        params = kernel_params(OPTS["tau"], OPTS["sigma_w"], (OPTS["eig_min"], OPTS["eig_max"]), 1.0, H, W)
        both = fastpath.LOCATE | fastpath.MOMENTS
        stages = [(f"torch path: {name}", with_path(False, fn)) for name, fn in stages] + [
            ("fast path: kernel, peaks only (fastpath.covariance, LOCATE)", lambda: fastpath.covariance(C, None, fastpath.LOCATE)),
            ("fast path: kernel, peaks + moments (fastpath.covariance)", lambda: fastpath.covariance(C, None, both, params)),
            ("fast path: covariance_from_response total", with_path(True, lambda: covariance_from_response(C, **OPTS))),
        ]
    return [(name, *timings(fn, repeats, 20)) for name, fn in stages]


def kernel_description() -> str:
    """Which build of the compiled kernel runs here (or why none does)."""
    if not fastpath.built():
        return "not built (torch path only)"
    names = {"avx512": "AVX-512", "avx2": "AVX2+FMA", "sse2": "SSE2", "portable": "portable C"}
    instance = fastpath.instance()
    if instance is None:
        return f"built, not used (torch path: {fastpath.ENV_DISABLE}=1 or a CPU without AVX2; {fastpath.ENV_ISA} picks one)"
    return f"{names[instance]} instance"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--breakdown", action="store_true", help="time each stage of the full step, N = 1000 NCC maps")
    ap.add_argument("--profile", action="store_true", help="torch profiler table of the full step, N = 1000")
    ap.add_argument("--keep-heap", action="store_true", help="keep freed memory in the heap, as the tracker does")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.keep_heap:
        from momentba_plugin.frontend.memory import keep_freed_memory

        keep_freed_memory()
    paired = fast_vs_torch(args.repeats) if fastpath.built() else []
    torch.set_num_threads(args.threads)
    rows = []
    with torch.inference_mode():
        for n in (1000, 10000):
            inner = max(1, 20000 // n)
            for kind, (C, valid) in (("synthetic", (synthetic_responses(n), None)), ("NCC", ncc_maps(n)[:2])):
                mu = torch.full((n, 2), 20.0) + torch.rand(n, 2) - 0.5
                t = timings(lambda: moment_covariance(C, mu, **OPTS), args.repeats, inner)
                rows.append((f"moment_covariance (given mu), {kind} maps", n, *t))
                t = timings(lambda: covariance_from_response(C, **OPTS), args.repeats, inner)
                rows.append((f"covariance_from_response (argmax + sub-pixel + moments), {kind} maps", n, *t))
                if valid is not None:
                    frac = 1 - float(valid.float().mean())
                    t = timings(lambda: covariance_from_response(C, valid=valid, **OPTS), args.repeats, inner)
                    rows.append((f"covariance_from_response with the border mask ({frac:.1%} cells masked), NCC maps", n, *t))
        ref, cur = noise_pair()
        pts = np.random.default_rng(1).uniform([40, 40], [600, 440], (1000, 2))
        t = timings(lambda: ncc_response_maps(ref, cur, pts + 0.3, pts + 1.0), max(3, args.repeats // 2), 1)
        rows.append(("ncc_response_maps (9x9 patch, 41x41 map, 640x480)", 1000, *t))

    load = os.getloadavg()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, inference mode, "
          f"heap kept: {args.keep_heap}; fast path: {kernel_description()}; "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores\n")
    if paired:
        print("| covariance_from_response, NCC maps | N | border mask | threads | torch best (ms) | torch median "
              "| fast best (ms) | fast median | speed-up (best) | fast: covariances / s (best) |\n"
              "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for n, share, threads, (t_torch, m_torch), (t_fast, m_fast) in paired:
            mask = "none" if share is None else f"{share:.1%} cells masked"
            print(f"| {args.repeats} repeats | {n} | {mask} | {threads} | {t_torch * 1e3:.3f} | {m_torch * 1e3:.3f} "
                  f"| {t_fast * 1e3:.3f} | {m_fast * 1e3:.3f} | {t_torch / t_fast:.2f}x | {n / t_fast:.3g} |")
        print()
    print("| step | N | best (ms) | median (ms) | per match, best (us) | matches / s, best |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, n, best, med in rows:
        print(f"| {name} | {n} | {best * 1e3:.3f} | {med * 1e3:.3f} | {best / n * 1e6:.3f} | {n / best:.3g} |")

    if args.breakdown:
        C = ncc_maps(1000)[0]
        with torch.inference_mode():
            stages = breakdown(C, args.repeats * 3)
        print("\n| stage (N = 1000 NCC maps, no mask) | best (ms) | median (ms) |\n| --- | ---: | ---: |")
        for name, best, med in stages:
            print(f"| {name} | {best * 1e3:.3f} | {med * 1e3:.3f} |")
    if args.profile:
        C = ncc_maps(1000)[0]
        with torch.inference_mode(), torch.profiler.profile() as prof:
            for _ in range(20):
                covariance_from_response(C, **OPTS)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
