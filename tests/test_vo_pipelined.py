"""`mapping.pipelined_ba`: the local BA of keyframe k solved in a worker while frame k+1 runs its
tracker step, applied at a fixed point of frame k+1 (before its pose-only step). Ground truth from
the oracle world (vo/simulation.py): exact projections plus noise of a known covariance. The oracle
ignores the search centres, the only input the pipeline computes from the pre-BA map, so there the
pipelined host must give exactly the synchronous host's trajectory."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import interrupt_when_written

from momentba_plugin.errors import SolverError
from momentba_plugin.io.trajectory import read_trajectory
from momentba_plugin.metrics import rpe
from momentba_plugin.vo import VisualOdometry, config_from_dict
from momentba_plugin.vo import local_mapping as lm
from momentba_plugin.vo import mapping_worker
from momentba_plugin.vo.config import MappingConfig
from momentba_plugin.vo.map import Map
from momentba_plugin.vo.runner import run_sequence
from momentba_plugin.vo.simulation import GeometricWorld, OracleTracker, geometric_sequence

CFG = {"frontend": {"num_features": 250}}


def pipelined(worker="process"):
    return {**CFG, "mapping": {"pipelined_ba": True, "ba_worker": worker}}


def run_vo(world, cfg, stop_after=None):
    """Run the VO over `world` (all frames, or the first `stop_after`), then finish(); returns
    (sequence, vo, rows popped in order)."""
    seq = geometric_sequence(world)
    vo = VisualOdometry(seq.camera, config_from_dict(cfg), tracker=OracleTracker(world, "anisotropic"))
    rows = []
    for i in range(len(seq) if stop_after is None else stop_after):
        vo.process(seq[i])
        rows += vo.pop_poses()
    vo.finish()
    rows += vo.pop_poses()
    return seq, vo, rows


def r_rel(seq, vo):
    _, T, idx = vo.trajectory
    return rpe(seq.groundtruth[idx], T)["r_rel"]["mean"]


# ------------------------------------------------------------------------------ end to end
def test_pipelined_run_tracks_every_frame_as_the_synchronous_one():
    seq, sync, _ = run_vo(GeometricWorld(80, seed=0), CFG)
    seq, vo, rows = run_vo(GeometricWorld(80, seed=0), pipelined())
    assert [r[0] for r in rows] == list(range(80))  # every frame once, in frame order
    assert vo.counters["ba_jobs"] == vo.counters["keyframes"] >= 5
    # the camera turns ~0.18 deg/frame; the oracle's noise allows ~0.05 deg (test_vo_run.py)
    assert r_rel(seq, vo) < 0.1
    np.testing.assert_array_equal(vo.trajectory[1], sync.trajectory[1])
    assert vo.counters["ba_outliers"] == sync.counters["ba_outliers"]
    report = vo.worker_report()
    assert report["kind"] == "process" and report["jobs"] == vo.counters["ba_jobs"]
    assert 0 < report["start_s"] < 30 and 0 < report["transfer_s"] < 5


def test_pipelined_output_does_not_depend_on_the_worker_or_its_timing(monkeypatch):
    _, first, _ = run_vo(GeometricWorld(60, seed=1), pipelined("process"))
    _, second, _ = run_vo(GeometricWorld(60, seed=1), pipelined("process"))
    rng = np.random.default_rng(0)
    solve = mapping_worker.run_solver

    def slow(job):  # a worker that answers after a random delay (the main thread waits for it)
        time.sleep(rng.uniform(0.0, 0.03))
        return solve(job)

    monkeypatch.setattr(mapping_worker, "run_solver", slow)
    _, delayed, _ = run_vo(GeometricWorld(60, seed=1), pipelined("thread"))
    for vo in (second, delayed):
        np.testing.assert_array_equal(vo.trajectory[2], first.trajectory[2])
        np.testing.assert_array_equal(vo.trajectory[1], first.trajectory[1])


def test_finish_applies_the_pending_bundle_adjustment():
    world = GeometricWorld(60, seed=0)
    seq = geometric_sequence(world)
    vo = VisualOdometry(seq.camera, config_from_dict(pipelined()), tracker=OracleTracker(world, "anisotropic"))
    i = 0
    while vo._pending is None or i < 20:  # stop right after a keyframe handed its BA to the worker
        vo.process(seq[i])
        i += 1
    pending = vo._pending
    assert vo.frame_indices[-1] == pending.index - 1  # its row waits for the BA
    vo.finish()
    assert vo.frame_indices[-1] == pending.index and vo._pending is None
    kf_rows = {ts: T for _, _, ts, T in vo.pop_keyframes()}
    T_written = vo.poses[-1]
    np.testing.assert_array_equal(T_written, kf_rows[pending.timestamp])  # the refined keyframe pose
    assert np.abs(np.linalg.inv(T_written) - pending.T_kf).max() > 1e-9  # ... not the pose-only one
    assert vo._worker._proc.poll() is not None  # the worker has exited


def test_a_loss_right_after_a_pipelined_keyframe_gives_the_synchronous_trajectory():
    def blanked():
        world = GeometricWorld(110, seed=0)
        world.blank = {60, 61, 62}
        return world

    _, sync, _ = run_vo(blanked(), CFG)
    seq, vo, rows = run_vo(blanked(), pipelined())
    idx = [r[0] for r in rows]
    assert idx == sorted(idx) and set(range(110)) - set(idx) == {60, 61, 62}
    # relocalised at 63 in the same map; that frame is a keyframe whose BA is pipelined too
    assert vo.counters["losses"] == 1 and len(vo.maps) == 1 and vo.relocalised_frames == [63]
    assert vo.counters["ba_jobs"] == vo.counters["keyframes"]
    assert {59, 63} <= {k[1] for k in vo.pop_keyframes()}  # 59's BA was pending when frame 60 was lost
    np.testing.assert_array_equal(vo.trajectory[1], sync.trajectory[1])


# ------------------------------------------------------------------------------ apply by id
def _small_map():
    """Three keyframes, five points (ids 0-4) seen by all; keyframe rows = tracks 0-4."""
    m = Map(max_keyframes=12)
    X = np.array([[0.0, 0, 4], [1, 0, 5], [0, 1, 6], [-1, 0, 5], [0, -1, 4]])
    pids = m.points.add(X, 0, np.tile([0.0, 0, -1], (5, 1)))
    for k in range(3):
        T = np.eye(4)
        T[0, 3] = -0.2 * k
        uv = X[:, :2] / X[:, 2:] * 500 + 320
        m.add_keyframe(k, float(k), T, np.arange(5), uv, np.tile(np.eye(2), (5, 1, 1)),
                       np.tile(np.eye(2), (5, 1, 1)), pids)
    return m


def test_apply_by_id_survives_culling_and_new_keyframes_between_submit_and_apply():
    m = _small_map()
    cfg = MappingConfig(window=2, min_fixed_keyframes=1)
    problem = lm.prepare_local_ba(m, m.keyframes[2], (500.0, 500.0, 320.0, 320.0), cfg)
    assert problem.keyframe_ids[: problem.n_free].tolist() == [1, 2]
    assert problem.point_ids.tolist() == [0, 1, 2, 3, 4]
    # the solver's answer, made up: new poses, points moved by their id, observation
    # (keyframe 2, point 3) an outlier
    T_new = problem.job["T_cw"].copy()
    T_new[:2, 2, 3] = [0.5, 0.7]
    out = {"T_cw": T_new, "points": problem.job["points"] + 10.0 * np.arange(5)[:, None],
           "inliers": np.ones(len(problem.job["uv"]), bool), "cost_initial": 1.0, "cost_final": 0.5, "time_s": 0.0}
    cam, pt = problem.job["cam_idx"], problem.job["pt_idx"]
    out["inliers"][(problem.keyframe_ids[cam] == 2) & (problem.point_ids[pt] == 3)] = False
    # ... while the map changed: point 1 culled, a keyframe and a new point (id 5) added, and the
    # rows of keyframe 2 grew (new tracks)
    m.remove_points([1])
    X5 = np.array([[2.0, 2, 7]])
    m.points.add(X5, 3, np.array([[0.0, 0, -1]]))
    kf3 = m.add_keyframe(3, 3.0, np.eye(4), np.arange(6), np.zeros((6, 2)), np.tile(np.eye(2), (6, 1, 1)),
                         np.tile(np.eye(2), (6, 1, 1)), np.array([0, -1, 2, 3, 4, 5]))
    kf2 = m.keyframes[2]
    kf2.point_id = np.concatenate([kf2.point_id, [5]])
    before0 = m.keyframes[0].T_cw.copy()
    res = lm.apply_local_ba(m, problem, out)

    assert res.free == [1, 2] and res.fixed == [0] and res.n_outliers == 1
    np.testing.assert_array_equal(m.keyframes[1].T_cw, T_new[0])
    np.testing.assert_array_equal(m.keyframes[2].T_cw, T_new[1])
    np.testing.assert_array_equal(m.keyframes[0].T_cw, before0)  # fixed
    np.testing.assert_array_equal(kf3.T_cw, np.eye(4))  # added after the submit
    assert m.points.id.tolist() == [0, 2, 3, 4, 5]  # the culled point stays culled
    for pid in (0, 2, 3, 4):
        idx, ok = m.points.index([pid])
        np.testing.assert_array_equal(m.points.xyz[idx[0]], problem.job["points"][pid] + 10.0 * pid)
    np.testing.assert_array_equal(m.points.xyz[-1], X5[0])
    # outlier (keyframe 2, point 3) detached there only (point 1's rows went with the point); the
    # observation of point 5 added after the submit kept
    assert kf2.point_id.tolist() == [0, -1, 2, -1, 4, 5]
    assert m.keyframes[1].point_id.tolist() == [0, -1, 2, 3, 4] and kf3.point_id[3] == 3


def test_apply_ignores_keyframes_that_left_the_map():
    m = _small_map()
    cfg = MappingConfig(window=3, min_fixed_keyframes=1)
    problem = lm.prepare_local_ba(m, m.keyframes[2], (500.0, 500.0, 320.0, 320.0), cfg)
    out = {"T_cw": problem.job["T_cw"] + 0.0, "points": problem.job["points"],
           "inliers": np.zeros(len(problem.job["uv"]), bool), "cost_initial": 1.0, "cost_final": 1.0, "time_s": 0.0}
    gone = int(problem.keyframe_ids[problem.n_free])  # a fixed one ...
    free_gone = int(problem.keyframe_ids[0])         # ... and a free one leave the map
    for kid in {gone, free_gone}:
        del m.keyframes[kid]
    lm.apply_local_ba(m, problem, out)
    for kf in m.keyframes.values():
        assert (kf.point_id == -1).all()  # every observation was an outlier


# ------------------------------------------------------------------------------ the workers
def _tiny_job():
    """A two-view BA job with a known answer: exact observations of 12 points (cost 0)."""
    rng = np.random.default_rng(3)
    X = rng.uniform([-1, -1, 4], [1, 1, 6], (12, 3))
    T = np.stack([np.eye(4), np.eye(4)])
    T[1, 0, 3] = -0.3
    K = np.array([500.0, 500.0, 320.0, 240.0])
    cam = np.repeat([0, 1], 12)
    pt = np.tile(np.arange(12), 2)
    Xc = X[pt] + T[cam, :3, 3]
    uv = Xc[:, :2] / Xc[:, 2:] * 500 + [320, 240]
    return dict(T_cw=T, points=X + 0.01, cam_idx=cam, pt_idx=pt, uv=uv, info=np.tile(np.eye(2), (24, 1, 1)), K=K,
                fixed=(0, 1), huber=5.991, max_iters=20)


@pytest.mark.parametrize("kind", ["process", "thread"])
def test_worker_solves_like_the_direct_call_and_reports_errors(kind):
    job = _tiny_job()
    worker = mapping_worker.make_worker(kind)
    try:
        worker.submit(job)
        got = worker.result()
        want = mapping_worker.run_solver(job)
        np.testing.assert_allclose(got["points"], want["points"], rtol=0, atol=1e-12)
        assert got["cost_final"] < 1e-12 < got["cost_initial"]
        bad = {**job, "info": np.full((24, 2, 2), np.nan)}  # invalid information: solve_ba raises
        worker.submit(bad)
        with pytest.raises(SolverError, match="information|info"):
            worker.result()
        with pytest.raises(SolverError, match="without a submitted job"):
            worker.result()
    finally:
        worker.close()
        worker.close()  # idempotent


def test_the_local_ba_runs_on_one_blas_thread_and_restores_the_setting(monkeypatch):
    from threadpoolctl import threadpool_info, threadpool_limits

    import momentba_plugin.ba.lm as ba_lm

    seen = []
    solve = ba_lm.solve_ba

    def recording_solve(**job):
        seen.append({lib["filepath"]: lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"})
        return solve(**job)

    monkeypatch.setattr(ba_lm, "solve_ba", recording_solve)
    with threadpool_limits(limits=2, user_api="blas"):  # as on a 2-core machine, whatever this one has
        before = {lib["filepath"]: lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}
        mapping_worker.run_solver(_tiny_job())
        after = {lib["filepath"]: lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}
    assert before and set(seen[0]) == set(before)        # numpy's and scipy's BLAS both found
    assert set(seen[0].values()) == {1}
    assert after == before


def test_a_dead_worker_process_is_a_solver_error_not_a_hang():
    worker = mapping_worker.ProcessWorker(timeout_s=30)
    worker.submit(_tiny_job())
    worker._proc.kill()
    t0 = time.monotonic()
    with pytest.raises(SolverError, match="connection lost"):
        worker.result()
    assert time.monotonic() - t0 < 10
    assert worker._proc.poll() is not None


def test_a_worker_past_its_timeout_is_a_solver_error(monkeypatch):
    monkeypatch.setattr(mapping_worker, "run_solver", lambda job: time.sleep(1.0))
    worker = mapping_worker.ThreadWorker(timeout_s=0.2)
    worker.submit(_tiny_job())
    with pytest.raises(SolverError, match="within 0.2 s"):
        worker.result()
    worker.close()


def test_the_worker_process_imports_no_torch():
    worker = mapping_worker.ProcessWorker()
    try:
        pid = worker._proc.pid
        worker.submit(_tiny_job())
        worker.result()
        maps = open(f"/proc/{pid}/maps").read() if os.path.exists(f"/proc/{pid}/maps") else ""
        if not maps:
            pytest.skip("no /proc")
        assert "libtorch" not in maps and "numpy" in maps
    finally:
        worker.close()
    assert worker._proc.poll() == 0  # exited on its own when its stdin closed


# ------------------------------------------------------------------------------ runner
SIGTERM_SCRIPT = """
import sys
from momentba_plugin.vo import config_from_dict, mapping_worker
from momentba_plugin.vo.runner import run_sequence
from momentba_plugin.vo.simulation import GeometricWorld, OracleTracker, geometric_sequence

launch = mapping_worker.ProcessWorker.__init__
def record(self, *a, **k):
    launch(self, *a, **k)
    open(sys.argv[2], "w").write(str(self._proc.pid))
mapping_worker.ProcessWorker.__init__ = record
world = GeometricWorld(1500, seed=0)
cfg = config_from_dict({"frontend": {"num_features": 200}, "mapping": {"pipelined_ba": True}})
summary = run_sequence(geometric_sequence(world), sys.argv[1], cfg, quiet=True, tracker=OracleTracker(world))
sys.exit(0 if summary["status"] == "finished" else 130)
"""


def test_sigterm_to_the_process_group_leaves_a_valid_trajectory_and_no_worker(tmp_path):
    out, pid_file = tmp_path / "out", tmp_path / "worker.pid"
    proc = subprocess.Popen([sys.executable, "-c", SIGTERM_SCRIPT, str(out), str(pid_file)], start_new_session=True)
    traj = out / "trajectory.txt"
    # SIGTERM to the group, as a terminal or `timeout` does: parent and worker
    rc = interrupt_when_written(proc, traj, 40, lambda: os.killpg(proc.pid, signal.SIGTERM))
    assert rc == 130
    data = json.loads((out / "run.json").read_text())
    assert data["status"] == "interrupted" and data["mapping_worker"]["jobs"] > 0
    t, T = read_trajectory(traj)
    assert len(T) == data["frames_tracked"] == len(data["frame_indices"]) > 40
    assert data["frame_indices"] == list(range(data["frames_processed"]))  # nothing left pending
    assert np.all(np.diff(t) > 0)
    worker_pid = int(pid_file.read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(worker_pid, 0)


def test_runner_writes_every_frame_in_order_with_the_worker_report(tmp_path):
    world = GeometricWorld(50, seed=2)
    summary = run_sequence(geometric_sequence(world), tmp_path, config_from_dict(pipelined("thread")), quiet=True,
                           tracker=OracleTracker(world))
    t, T = read_trajectory(tmp_path / "trajectory.txt")
    assert summary["frame_indices"] == list(range(50)) and len(T) == 50 and np.all(np.diff(t) > 0)
    assert summary["mapping_worker"]["kind"] == "thread"
    assert "ba_wait" in summary["timings_ms_per_frame"]


def test_ctrl_c_mid_run_still_writes_every_frame_done(tmp_path):
    world = GeometricWorld(60, seed=0)
    seq = geometric_sequence(world)
    base = seq.loader

    def interrupted(i):
        if i == 35:
            raise KeyboardInterrupt
        return base(i)

    seq.loader = interrupted
    summary = run_sequence(seq, tmp_path, config_from_dict(pipelined()), quiet=True, tracker=OracleTracker(world))
    t, T = read_trajectory(tmp_path / "trajectory.txt")
    assert summary["status"] == "interrupted"
    assert summary["frame_indices"] == list(range(35)) and len(T) == 35
    assert summary["mapping_worker"]["jobs"] > 0
