"""Bundle-adjustment benchmark: our solver against g2o, GTSAM, COLMAP's Ceres and scipy, same start.

Run in the separate bench venv (g2opy, gtsam, pycolmap are benchmark extras, never dependencies):

    /work/bench-venv/bin/python benchmarks/bench_ba.py [--sizes 10x1000 20x3000 50x10000] [--seed 0]

Every solver starts from the same perturbed poses/points of `ba_problems.make_problem` (anisotropic
pixel noise, the first two poses fixed) and every final cost is re-evaluated with OUR cost
(`ba_cost`: sum of Huber(e) with e^2 = r^T W r, k^2 = 5.991). Wall time is the solve call only
(graph building excluded for the C++ solvers; our time includes input validation). BLAS runs on
one thread unless OPENBLAS_NUM_THREADS is set, since the C++ solvers run single-threaded too.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.ba_problems import make_problem  # noqa: E402
from momentba_plugin.ba import ba_cost, solve_ba  # noqa: E402
from momentba_plugin.geometry.lie import make_pose, so3_exp  # noqa: E402

HUBER = 5.991


def run_ours(pb, max_iters=50):
    r = solve_ba(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, fixed=pb.fixed,
                 huber=HUBER, max_iters=max_iters)
    return r.T_cw, r.points, r.iterations, r.time_s, r.status


def run_g2o(pb, iterations=20):
    """g2o (ORB-SLAM's local BA setup): EdgeSE3ProjectXYZ with the full 2x2 information, Huber
    sqrt(5.991), LM on BlockSolverSE3 + LinearSolverEigen. Returns also g2o's own chi2."""
    import g2opy as g2o

    opt = g2o.SparseOptimizer()
    opt.set_algorithm(g2o.OptimizationAlgorithmLevenberg(g2o.BlockSolverSE3(g2o.LinearSolverEigenSE3())))
    M = len(pb.T_init)
    for c in range(M):
        v = g2o.VertexSE3Expmap()
        v.set_id(c)
        v.set_estimate(g2o.SE3Quat(pb.T_init[c, :3, :3], pb.T_init[c, :3, 3]))
        v.set_fixed(c in pb.fixed)
        opt.add_vertex(v)
    for j, X in enumerate(pb.points_init):
        v = g2o.VertexPointXYZ()
        v.set_id(M + j)
        v.set_estimate(X)
        v.set_marginalized(True)
        opt.add_vertex(v)
    fx, fy, cx, cy = pb.K
    delta = np.sqrt(HUBER)
    for i in range(len(pb.uv)):
        e = g2o.EdgeSE3ProjectXYZ()
        e.set_vertex(0, opt.vertex(M + int(pb.pt_idx[i])))
        e.set_vertex(1, opt.vertex(int(pb.cam_idx[i])))
        e.set_measurement(pb.uv[i])
        e.set_information(0.5 * (pb.info[i] + pb.info[i].T))
        e.set_robust_kernel(g2o.RobustKernelHuber(delta))
        e.fx, e.fy, e.cx, e.cy = fx, fy, cx, cy
        opt.add_edge(e)
    t0 = time.perf_counter()
    opt.initialize_optimization()
    opt.compute_active_errors()
    chi2_start = opt.active_robust_chi2()
    iters = opt.optimize(iterations)
    wall = time.perf_counter() - t0
    opt.compute_active_errors()
    chi2_end = opt.active_robust_chi2()
    T = np.stack([opt.vertex(c).estimate().matrix() for c in range(M)])
    P = np.stack([opt.vertex(M + j).estimate() for j in range(len(pb.points_init))])
    return T, P, iters, wall, f"g2o chi2 {chi2_start:.1f} -> {chi2_end:.1f}"


def run_gtsam(pb, max_iters=100):
    """GTSAM: GenericProjectionFactorCal3_S2 with Gaussian.Information(W) inside a Huber robust model, LM."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    Kc = gtsam.Cal3_S2(pb.K[0], pb.K[1], 0.0, pb.K[2], pb.K[3])
    X = lambda c: gtsam.symbol("x", c)  # noqa: E731
    L = lambda j: gtsam.symbol("l", j)  # noqa: E731
    for c, T in enumerate(pb.T_init):
        Twc = np.linalg.inv(T)
        values.insert(X(c), gtsam.Pose3(Twc))
        if c in pb.fixed:
            graph.add(gtsam.NonlinearEqualityPose3(X(c), gtsam.Pose3(Twc)))
    for j, P in enumerate(pb.points_init):
        values.insert(L(j), gtsam.Point3(*P))
    huber = gtsam.noiseModel.mEstimator.Huber.Create(np.sqrt(HUBER))
    for i in range(len(pb.uv)):
        W = 0.5 * (pb.info[i] + pb.info[i].T)
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Gaussian.Information(W))
        graph.add(gtsam.GenericProjectionFactorCal3_S2(pb.uv[i], noise, X(int(pb.cam_idx[i])), L(int(pb.pt_idx[i])), Kc))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iters)
    t0 = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    wall = time.perf_counter() - t0
    T = np.stack([np.linalg.inv(result.atPose3(X(c)).matrix()) for c in range(len(pb.T_init))])
    P = np.stack([result.atPoint3(L(j)) for j in range(len(pb.points_init))])
    return T, P, optimizer.iterations(), wall, f"graph.error {graph.error(result):.1f}"


def run_scipy(pb, max_nfev=100):
    """scipy.optimize.least_squares (trf, sparse Jacobian by finite differences, loss='huber' on the
    whitened residuals with f_scale = sqrt(5.991): scipy's cost then equals ours)."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    from momentba_plugin.ba.problem import whitening_factors

    U, _ = whitening_factors(pb.info)
    free = np.array([c for c in range(len(pb.T_init)) if c not in pb.fixed])
    slot = np.full(len(pb.T_init), -1)
    slot[free] = np.arange(free.size)
    n_c, n_p, O = free.size, len(pb.points_init), len(pb.uv)
    fx, fy, cx, cy = pb.K

    def unpack(x):
        xi = x[: 6 * n_c].reshape(n_c, 6)
        T = pb.T_init.copy()
        T[free] = make_pose(so3_exp(xi[:, 3:]), np.zeros(3)) @ pb.T_init[free]
        T[free, :3, 3] += xi[:, :3]
        return T, x[6 * n_c:].reshape(n_p, 3)

    def residuals(x):
        T, P = unpack(x)
        Xc = np.einsum("oij,oj->oi", T[pb.cam_idx, :3, :3], P[pb.pt_idx]) + T[pb.cam_idx, :3, 3]
        r = pb.uv - np.stack([fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy], 1)
        return np.einsum("oij,oj->oi", U, r).ravel()

    A = lil_matrix((2 * O, 6 * n_c + 3 * n_p), dtype=int)
    rows = np.arange(O)
    for k in range(2):
        for d in range(6):
            has = slot[pb.cam_idx] >= 0
            A[2 * rows[has] + k, 6 * slot[pb.cam_idx[has]] + d] = 1
        for d in range(3):
            A[2 * rows + k, 6 * n_c + 3 * pb.pt_idx + d] = 1
    x0 = np.concatenate([np.zeros(6 * n_c), pb.points_init.ravel()])
    t0 = time.perf_counter()
    sol = least_squares(residuals, x0, jac_sparsity=A.tocsr(), method="trf", x_scale="jac", loss="huber",
                        f_scale=np.sqrt(HUBER), max_nfev=max_nfev, ftol=1e-10, xtol=1e-12)
    wall = time.perf_counter() - t0
    T, P = unpack(sol.x)
    return T, P, sol.nfev, wall, sol.message[:40]


def run_colmap(pb, max_iters=50):
    """COLMAP's Ceres BA via pycolmap, isotropic weights (COLMAP has no per-observation information)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    fx, fy, cx, cy = pb.K
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[fx, fy, cx, cy], camera_id=1)
    rec.add_camera(cam)
    rig_api = hasattr(pycolmap, "Rig")
    if rig_api:
        rig = pycolmap.Rig(rig_id=1)
        rig.add_ref_sensor(cam.sensor_id)
        rec.add_rig(rig)
    p3d = [rec.add_point3D(pb.points_init[j], pycolmap.Track()) for j in range(len(pb.points_init))]
    for c, T in enumerate(pb.T_init):
        pts2d = [pycolmap.Point2D(pb.uv[i]) for i in np.flatnonzero(pb.cam_idx == c)]
        img = pycolmap.Image(name=f"{c}.png", points2D=pts2d, camera_id=1, image_id=c + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3])
        if rig_api:
            frame = pycolmap.Frame(frame_id=c + 1, rig_id=1)
            frame.add_data_id(img.data_id)
            frame.rig_from_world = pose
            rec.add_frame(frame)
            img.frame_id = c + 1
        else:
            img.cam_from_world = pose
        rec.add_image(img)
        for k, i in enumerate(np.flatnonzero(pb.cam_idx == c)):
            rec.add_observation(p3d[pb.pt_idx[i]], pycolmap.TrackElement(c + 1, k))
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = False
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    ceres = opts.ceres if hasattr(opts, "ceres") else opts   # pycolmap >= 3.12 nests the Ceres options
    ceres.solver_options.max_num_iterations = max_iters
    ceres.solver_options.num_threads = 1
    ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    ceres.loss_function_scale = float(np.sqrt(HUBER))
    config = pycolmap.BundleAdjustmentConfig()
    for c in range(len(pb.T_init)):
        config.add_image(c + 1)
        if c in pb.fixed:
            config.set_constant_rig_from_world_pose(c + 1) if rig_api else config.set_constant_cam_pose(c + 1)
    t0 = time.perf_counter()
    ba = pycolmap.create_default_bundle_adjuster(opts, config, rec)
    summary = ba.solve()
    wall = time.perf_counter() - t0
    T = np.stack([rec.image(c + 1).cam_from_world().matrix() for c in range(len(pb.T_init))])
    T = np.concatenate([T, np.tile([[[0, 0, 0, 1.0]]], (len(T), 1, 1))], 1)
    P = np.stack([rec.point3D(p3d[j]).xyz for j in range(len(pb.points_init))])
    ceres_summary = getattr(summary, "ceres_summary", summary)
    iters = getattr(ceres_summary, "num_successful_steps", None)
    if iters is not None:
        iters += ceres_summary.num_unsuccessful_steps
    return T, P, iters, wall, "isotropic weights (unit information)"


SOLVERS = {"ours": run_ours, "g2o": run_g2o, "gtsam": run_gtsam, "colmap": run_colmap, "scipy": run_scipy}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["10x1000", "20x3000", "50x10000"])
    ap.add_argument("--solvers", nargs="+", default=list(SOLVERS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="take the best wall time of this many runs (ours, g2o)")
    args = ap.parse_args(argv)
    for size in args.sizes:
        n_c, n_p = map(int, size.split("x"))
        pb = make_problem(n_c, n_p, seed=args.seed)
        cost0 = ba_cost(pb.T_init, pb.points_init, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, huber=HUBER)
        print(f"\n## {n_c} keyframes / {n_p} points / {len(pb.uv)} observations, fixed {pb.fixed}, "
              f"start cost {cost0:.1f}")
        print("| solver | final cost (ours) | (cost - g2o) / g2o | iterations | wall s | time / g2o | note |")
        print("|---|---:|---:|---:|---:|---:|---|")
        rows, g2o_time, g2o_cost = [], None, None
        for name in args.solvers:
            try:
                reps = args.repeat if name in ("ours", "g2o") else 1
                best = None
                for _ in range(reps):
                    out = SOLVERS[name](pb)
                    best = out if best is None or out[3] < best[3] else best
                T, P, iters, wall, note = best
                cost = ba_cost(T, P, pb.cam_idx, pb.pt_idx, pb.uv, pb.info, pb.K, huber=HUBER)
            except Exception as exc:  # benchmark extras may be missing or differ in API: report and go on
                rows.append((name, None, None, None, f"failed: {type(exc).__name__}: {str(exc)[:90]}"))
                continue
            if name == "g2o":
                g2o_time, g2o_cost = wall, cost
            rows.append((name, cost, iters, wall, note))
        for name, cost, iters, wall, note in rows:
            ratio = f"{wall / g2o_time:.2f}" if (wall is not None and g2o_time) else "-"
            c = f"{cost:.4f}" if cost is not None else "-"
            w = f"{wall:.3f}" if wall is not None else "-"
            rel = f"{(cost - g2o_cost) / g2o_cost:+.1e}" if (cost is not None and g2o_cost) else "-"
            print(f"| {name} | {c} | {rel} | {iters if iters is not None else '-'} | {w} | {ratio} | {note} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
