"""The VO host end to end on a geometric world with exact ground truth: an oracle tracker returns
each point's true projection plus noise drawn from a known covariance (no images involved), so
these tests measure the host itself: initialisation, tracking, mapping, recovery, outputs."""
import json

import numpy as np
import pytest

from momentba_plugin.errors import DatasetError
from momentba_plugin.geometry.camera import PinholeCamera
from momentba_plugin.io.trajectory import read_trajectory
from momentba_plugin.metrics import align_trajectory, ate, rpe
from momentba_plugin.vo import VisualOdometry, config_from_dict
from momentba_plugin.vo.runner import run_sequence
from momentba_plugin.vo.simulation import GeometricWorld, OracleTracker, geometric_sequence

CFG = {"frontend": {"num_features": 250}}


def run_vo(world, covariance="anisotropic", cfg=CFG):
    seq = geometric_sequence(world)
    vo = VisualOdometry(seq.camera, config_from_dict(cfg), tracker=OracleTracker(world, covariance))
    for f in seq:
        vo.process(f)
    vo.finish()
    return seq, vo


def path_length(T):
    return np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()


def test_short_run_tracks_every_frame_with_small_error():
    world = GeometricWorld(100, seed=0)
    seq, vo = run_vo(world)
    ts, T, idx = vo.trajectory
    assert idx.tolist() == list(range(100))  # initialisation back-fills the frames before it
    np.testing.assert_array_equal(ts, seq.timestamps)
    r = rpe(seq.groundtruth[idx], T, delta=1, align="sim3")
    rot_per_frame = rpe(seq.groundtruth, np.repeat(np.eye(4)[None], 100, 0), align="none")["r_rel"]["mean"]
    # the camera turns ~0.18 deg/frame; the oracle's noise (up to 1 px at f = 320 px) allows ~0.05 deg
    assert r["r_rel"]["mean"] < 0.1 < rot_per_frame
    assert ate(seq.groundtruth[idx], T)["rmse"] < 0.01 * path_length(world.T_wc)
    assert len(vo.maps) == 1 and vo.counters["keyframes"] >= 5
    assert "losses" not in vo.counters and "relocalisation_attempts" not in vo.counters  # never lost


def test_anisotropic_information_beats_constant_weights():
    # strongly anisotropic noise (eigenvalues 0.01..2 px^2): weighting by the true covariance must
    # reduce the rotation error clearly on every seed. The oracle's covariances are exact, so the
    # initial BA uses them without the floor meant for a tracker's approximate ones (with it: 0.088
    # vs 0.090 deg/frame on seed 0) and with their shapes (initializer.ba_isotropic off)
    exact = {**CFG, "initializer": {"ba_min_variance_px2": 0.0, "ba_isotropic": False}}
    for seed in (0, 1):
        errs = {}
        for cov in ("anisotropic", "constant"):
            world = GeometricWorld(90, seed=seed, eig_small=0.01, eig_large=2.0)
            seq, vo = run_vo(world, cov, exact)
            _, T, idx = vo.trajectory
            assert len(idx) == 90
            errs[cov] = rpe(seq.groundtruth[idx], T)["r_rel"]["mean"]
        assert errs["anisotropic"] < 0.9 * errs["constant"], errs


def _run_with_blank_frames(seed=0, blank=range(60, 63), cfg=CFG, frames=110):
    world = GeometricWorld(frames, seed=seed)
    world.blank = set(blank)
    seq, vo = run_vo(world, cfg=cfg)
    return world, seq, vo


def _scale_ratio(seq, T, idx, first_lost, first_after):
    """Sim(3) scale of the part after the gap over the part before it (1: the same scale)."""
    scales = [align_trajectory(seq.groundtruth[idx[part]], T[part], "sim3")[3]
              for part in (idx < first_lost, idx >= first_after)]
    return scales[1] / scales[0]


def test_blank_frames_are_lost_then_relocalised_in_the_same_map():
    world, seq, vo = _run_with_blank_frames()
    _, T, idx = vo.trajectory
    assert set(range(110)) - set(idx.tolist()) == {60, 61, 62}
    assert len(vo.maps) == 1 and vo.counters["losses"] == 1 and vo.counters["relocalisations"] == 1
    assert vo.relocalised_frames == [63] and vo.counters["relocalisation_attempts"] == 4  # 60, 61, 62 fail
    assert "new_maps" not in vo.counters
    assert ate(seq.groundtruth[idx], T)["rmse"] < 0.02 * path_length(world.T_wc)


def test_blank_frames_keep_the_scale_across_the_loss():
    # relocalisation continues in the same map, so the scale after the gap is the map's own: seeds
    # 0-7 gave ratios 0.974-1.015 (before relocalisation, a new map scaled by the last speed: 0.51-1.21)
    ratios = []
    for seed in range(4):
        _, seq, vo = _run_with_blank_frames(seed)
        _, T, idx = vo.trajectory
        assert vo.relocalised_frames == [63], seed
        ratios.append(_scale_ratio(seq, T, idx, 60, 63))
    assert np.all(np.abs(np.array(ratios) - 1.0) < 0.10), ratios


def test_relocalisation_is_deterministic():
    runs = [_run_with_blank_frames(seed=1, blank=range(40, 43), frames=60)[2].trajectory for _ in range(2)]
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("wait", [5, 20])
def test_a_new_map_replaces_the_lost_one_only_after_max_lost_frames(wait):
    # relocalisation made impossible (min_inliers above any match count): the initialisation that
    # runs beside it (restarted at 63, the first frame after the blank ones) may build its map
    # only once `wait` frames failed to relocalise (60, 61, ...); the frames waited are back-filled
    cfg = {**CFG, "relocalisation": {"max_lost_frames": wait, "min_inliers": 10 ** 6}}
    world, seq, vo = _run_with_blank_frames(cfg=cfg)
    _, T, idx = vo.trajectory
    assert vo.counters["new_maps"] == 1 and len(vo.maps) == 2 and vo.relocalised_frames == []
    assert vo.maps[1]["anchor"] == "extrapolated" and vo.maps[1]["start_frame"] == 63
    assert vo.maps[1]["initialised_at"] >= 60 + wait - 1  # the wait-th failed frame may build it
    assert set(range(110)) - set(idx.tolist()) == {60, 61, 62}


def test_without_relocalisation_a_new_map_starts_at_the_loss():
    cfg = {**CFG, "relocalisation": {"max_lost_frames": 0}}
    _, _, vo = _run_with_blank_frames(cfg=cfg)
    assert len(vo.maps) == 2 and vo.counters["new_maps"] == 1  # re-initialised at once, as before relocalisation
    assert "relocalisation_attempts" not in vo.counters


def test_distorted_camera_measurements_are_undistorted():
    cam = PinholeCamera(320.0, 320.0, 319.5, 239.5, 640, 480, "radtan", (-0.25, 0.06, 0.0005, -0.0003))
    world = GeometricWorld(80, seed=2, camera=cam)
    seq, vo = run_vo(world)
    _, T, idx = vo.trajectory
    assert len(idx) == 80
    assert rpe(seq.groundtruth[idx], T)["r_rel"]["mean"] < 0.12


def test_stationary_camera_never_initialises():
    world = GeometricWorld(40, seed=0)
    world.T_wc[:] = world.T_wc[0]
    _, vo = run_vo(world)
    assert len(vo.frame_indices) == 0 and vo.maps == [] and vo.counters["init_attempts"] > 30


def test_runner_outputs_are_consistent(tmp_path):
    world = GeometricWorld(70, seed=1)
    seq = geometric_sequence(world)
    base = seq.loader

    def flaky(i):
        if i == 30:
            raise DatasetError("frame 30: unreadable image (test)")
        return base(i)

    seq.loader = flaky
    cfg = config_from_dict({**CFG, "output": {"json_every": 10}})
    summary = run_sequence(seq, tmp_path, cfg, quiet=True, tracker=OracleTracker(world))
    t, T = read_trajectory(tmp_path / "trajectory.txt")
    data = json.loads((tmp_path / "run.json").read_text())
    assert data == json.loads(json.dumps(summary, default=float))
    assert data["status"] == "finished" and data["frames_total"] == 70
    assert data["skipped_frame_indices"] == [30]
    idx = np.array(data["frame_indices"])
    assert len(idx) == len(T) == data["frames_tracked"] and 30 not in idx
    np.testing.assert_allclose(t, seq.timestamps[idx], atol=1e-9)
    assert data["frames_tracked"] + data["frames_lost"] + 1 == 70
    # the written poses are the VO's: compare with ground truth after Sim(3) alignment
    assert rpe(seq.groundtruth[idx], T)["r_rel"]["mean"] < 0.15
    tk, Tk = read_trajectory(tmp_path / "keyframes.txt")
    assert len(Tk) == data["keyframes"] >= 3 and np.all(np.diff(tk) > 0)
    for key in ("fps", "real_time_factor", "timings_ms_per_frame", "versions", "covariance", "lost_frame_indices"):
        assert key in data
    assert data["covariance"]["measurements"] > 0


def test_max_frames_limits_the_run(tmp_path):
    world = GeometricWorld(60, seed=0)
    summary = run_sequence(geometric_sequence(world), tmp_path, config_from_dict(CFG), max_frames=25, quiet=True,
                           tracker=OracleTracker(world))
    assert summary["frames_total"] == 25 and max(summary["frame_indices"]) <= 24


def test_runner_reads_the_images_only(tmp_path):
    """The VO reads no depth maps or labels (Sequence.images_only): a folder whose depth files
    cannot be read runs with no frame skipped, while reading its frames whole fails."""
    from momentba_plugin.io import load_sequence
    from momentba_plugin.io.synthetic import write_synthetic
    from momentba_plugin.synth import render_sequence

    folder = write_synthetic(render_sequence("corridor", 8, seed=4, width=160, height=120), tmp_path / "seq",
                             progress=False)
    for p in [*(folder / "depth").glob("*.png"), *(folder / "labels").glob("*.png")]:
        p.write_bytes(b"not a png")
    seq = load_sequence(folder)
    with pytest.raises(DatasetError):
        seq[0]
    summary = run_sequence(seq, tmp_path / "out", config_from_dict({"frontend": {"kind": "ncc", "num_features": 200}}),
                           quiet=True)
    assert summary["frames_processed"] == 8 and summary["skipped_frame_indices"] == []
