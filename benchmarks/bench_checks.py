"""Cost of the argument checks (`momentba_plugin.checks`) against the calls they guard, on VO-sized inputs.

    .venv/bin/python benchmarks/bench_checks.py [--repeats 7]

For each public call: the time of exactly the checks it runs on its arguments (the same functions
with the same inputs, timed alone) and the time of the whole call, both as the median of
``--repeats`` runs on one thread; the ratio is the overhead. Sizes: a local BA of 10 keyframes x
1000 points (~6600 observations, 10 iterations as the VO's local BA), pose-only with 300
observations, the ncc tracker with 1000 keypoints on 640x480, moment covariances of 1000 41x41 maps.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.ba_problems import make_problem  # noqa: E402
from momentba_plugin import checks, moment_covariance  # noqa: E402
from momentba_plugin.ba import solve_ba, solve_pose  # noqa: E402
from momentba_plugin.covariance import checks as cov_checks  # noqa: E402
from momentba_plugin.errors import SolverError  # noqa: E402
from momentba_plugin.frontend import SimilarityTracker  # noqa: E402
from momentba_plugin.frontend.image import check_points  # noqa: E402


def median_time(fn, repeats: int) -> float:
    """Median wall time (s) of fn() over `repeats` runs (after one warm-up run)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def ba_checks(T, X, cam, pt, uv, info, fixed):
    """The checks `build_problem` runs (the SPD test of info is the whitening itself, not counted)."""
    T = checks.rigid_transforms(T, "T_cw", error=SolverError)
    X = checks.real_array(X, "points", (3,), error=SolverError)
    uv = checks.real_array(uv, "uv", (2,), error=SolverError)
    checks.index_array(cam, "cam_idx", len(T), error=SolverError, n=len(uv))
    checks.index_array(pt, "pt_idx", len(X), error=SolverError, n=len(uv))
    checks.real_array(info, "info", (2, 2), error=SolverError, n=len(uv), finite=False)
    checks.index_array(np.asarray(fixed), "fixed", len(T), error=SolverError)
    checks.number(5.991, "huber", error=SolverError, minimum=0.0, strict=True, allow_inf=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []

    pb = make_problem(10, 1000, seed=0)
    ba_in = (pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info)
    t_chk = median_time(lambda: ba_checks(*ba_in, pb.fixed), args.repeats)
    t_all = median_time(lambda: solve_ba(*ba_in, pb.K, fixed=pb.fixed, max_iters=10), args.repeats)
    rows.append((f"solve_ba 10 x 1000 ({len(pb.uv)} obs, 10 iters)", t_chk, t_all))

    pose_pb = make_problem(3, 300, seed=1, keep_prob=1.0, track_length=(3, 3))
    m = pose_pb.cam_idx == 2
    pose_in = (pose_pb.T_true[2], pose_pb.points_true[pose_pb.pt_idx[m]], pose_pb.uv[m], pose_pb.info[m])
    n = int(m.sum())

    def pose_checks():  # solve_pose's own (pose, counts, uv, points), then build_problem's
        checks.as_real(pose_in[0], "T_cw", error=SolverError)
        checks.integer(4, "rounds", error=SolverError, minimum=1)
        checks.integer(10, "iters_per_round", error=SolverError, minimum=1)
        checks.real_array(pose_in[2], "uv", (2,), error=SolverError)
        checks.real_array(pose_in[1], "points_w", (3,), error=SolverError)
        ba_checks(pose_in[0][None], pose_in[1], np.zeros(n, np.int64), np.arange(n), pose_in[2], pose_in[3], ())

    t_chk = median_time(pose_checks, args.repeats)
    t_all = median_time(lambda: solve_pose(*pose_in, pose_pb.K), args.repeats)
    rows.append((f"solve_pose ({n} obs)", t_chk, t_all))

    rng = np.random.default_rng(0)
    big = cv2.GaussianBlur(rng.random((520, 680)).astype(np.float32), (0, 0), 2.0)
    big = (255 * (big - big.min()) / (big.max() - big.min())).astype(np.uint8)
    a, b = big[20:500, 20:660], big[21:501, 23:663]
    tracker = SimilarityTracker("ncc", num_features=1000)
    kps = tracker.detect(a)
    pred = kps + [3.0, 1.0]

    def track_checks():
        k = check_points("ref_kps", kps, finite=False)
        c = check_points("predicted", pred, len(k), finite=False)
        _ = ~((np.abs(k) <= 1e6) & (np.abs(c) <= 1e6)).all(axis=1)

    t_chk = median_time(track_checks, args.repeats)
    t_all = median_time(lambda: tracker.track(a, b, kps, predicted=pred), args.repeats)
    rows.append((f"SimilarityTracker.track ncc ({len(kps)} kps, 640x480)", t_chk, t_all))

    R = torch.randn(1000, 41, 41, generator=torch.Generator().manual_seed(0))
    mu = torch.full((1000, 2), 20.0)

    def cov_arg_checks():
        resp, _ = cov_checks.response_maps(R, None)
        cov_checks.points("mu", mu, resp.shape[0], resp)
        for name in ("tau", "sigma_w", "cell_size"):
            cov_checks.positive(name, 0.1)
        cov_checks.eig_bounds(0.25, 100.0)

    t_chk = median_time(cov_arg_checks, args.repeats)
    t_all = median_time(lambda: moment_covariance(R, mu, tau=0.1, eig_min=0.25, eig_max=100.0), args.repeats)
    rows.append(("moment_covariance (1000 maps 41x41)", t_chk, t_all))

    print(f"{'call':58s} {'checks':>10s} {'call':>10s} {'overhead':>9s}")
    for name, c, t in rows:
        print(f"{name:58s} {c * 1e6:8.1f}us {t * 1e3:8.2f}ms {100 * c / t:8.3f}%")


if __name__ == "__main__":
    main()
