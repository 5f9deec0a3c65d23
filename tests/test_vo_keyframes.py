"""The keyframe policy (docs/vo.md "Keyframes"): the decision (lm.need_keyframe), the covisible
reference keyframe (lm.reference_count), redundant keyframe culling (lm.cull_redundant_keyframes),
and their effect end to end on the oracle world (vo/simulation.py: exact projections plus noise of
a known covariance, tracks that never fail while the point is visible)."""
import numpy as np
import pytest

from momentba_plugin.errors import ConfigError
from momentba_plugin.metrics import rpe
from momentba_plugin.vo import VisualOdometry, config_from_dict
from momentba_plugin.vo import local_mapping as lm
from momentba_plugin.vo.config import MappingConfig
from momentba_plugin.vo.map import Map
from momentba_plugin.vo.simulation import GeometricWorld, OracleTracker, geometric_sequence

ORB = {"keyframe_reference": "covisible", "keyframe_weak_ratio": 0.25, "keyframe_cull_redundancy": 0.9}


# ------------------------------------------------------------------------------ the decision
@pytest.mark.parametrize("since, mapped, ref, tracks, baseline, busy, want", [
    (0, 10, 100, 900, 1.0, False, False),   # before keyframe_min_frames: never
    (1, 95, 100, 900, 0.0, False, False),   # 95 >= 0.9 x 100, no baseline: none
    (1, 85, 100, 900, 0.0, False, True),    # ratio
    (1, 85, 100, 900, 0.0, True, False),    # ratio, but local mapping busy: deferred
    (1, 95, 100, 900, 0.1, True, False),    # baseline, busy: deferred
    (1, 95, 100, 900, 0.1, False, True),    # baseline
    (1, 20, 100, 900, 0.0, True, True),     # weak (20 < 0.25 x 100): urgent, inserted while busy
    (1, 95, 100, 100, 0.0, True, True),     # too few live tracks: urgent
    (10, 95, 100, 900, 0.0, True, True),    # max frames: urgent
])
def test_decision(since, mapped, ref, tracks, baseline, busy, want):
    cfg = MappingConfig(keyframe_weak_ratio=0.25)
    assert lm.need_keyframe(cfg, since, mapped, ref, tracks, baseline, mapping_busy=busy) is want


def test_default_decision_ignores_the_busy_flag_only_through_its_settings():
    # the default (weak ratio 0, busy frames 0) is the ratio rule before the policy options
    cfg = MappingConfig()
    assert lm.need_keyframe(cfg, 1, 20, 100, 900, 0.0) and not lm.need_keyframe(cfg, 1, 95, 100, 900, 0.0)
    assert not lm.need_keyframe(cfg, 1, 20, 100, 900, 0.0, mapping_busy=True)  # not weak with ratio 0


# ------------------------------------------------------------------------------ reference and culling
def _kf(m, point_ids):
    n = len(point_ids)
    eye = np.broadcast_to(np.eye(2), (n, 2, 2))
    return m.add_keyframe(len(m.keyframes), 0.0, np.eye(4), np.arange(n), np.zeros((n, 2)), eye, eye,
                          np.asarray(point_ids, np.int64))


def _map(rows):
    m = Map(max_keyframes=30)
    m.points.add(np.ones((20, 3)), 0, np.zeros((20, 3)))
    for r in rows:
        _kf(m, r)
    return m


def test_reference_is_the_keyframe_seeing_most_live_points_and_counts_well_observed_points():
    # points 0-4 seen by kf 0, 1, 2; 5-9 by kf 1 and 3; kf 3 also sees 10-11 alone
    m = _map([[0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 5, 6, 7, 8, 9], [0, 1, 2, 3, 4, -1], [5, 6, 7, 8, 9, 10, 11]])
    ref, n = lm.reference_count(m, np.array([5, 6, 7, 10, 11]), 3)
    assert ref == 3 and n == 0   # kf 3 sees 5 of them (kf 1: 3); none of its points has 3 observers
    ref, n = lm.reference_count(m, np.array([5, 6, 7, 10, 11]), 2)
    assert ref == 3 and n == 5   # points 5-9 have 2 observers
    ref, n = lm.reference_count(m, np.array([0, 1]), 3)
    assert ref == 2 and n == 5   # kf 0, 1, 2 tie with 2: the newest; its 5 points have 3 observers
    assert lm.reference_count(Map(), np.array([1]), 3) == (-1, 0)


def test_culling_removes_redundant_keyframes_keeps_one_of_a_pair_and_never_the_ends():
    seen_by_all = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
    # kf 0 and 4 (the ends) are as redundant as kf 1-3; of kf 1-3 (each seen by 4 others) the
    # first two go, after which kf 3's points have only 2 other observers left
    m = _map([seen_by_all] * 5)
    gone = lm.cull_redundant_keyframes(m, 0.9, 3)
    assert [k.id for k in gone] == [1, 2] and list(m.keyframes) == [0, 3, 4]
    # 9 of 10 points redundant is enough at 0.9, 8 of 10 is not
    m = _map([seen_by_all, seen_by_all, seen_by_all[:9] + [10], seen_by_all, seen_by_all])
    assert [k.id for k in lm.cull_redundant_keyframes(m, 0.9, 3)] == [1, 2]
    m = _map([seen_by_all, seen_by_all[:8] + [10, 11], seen_by_all, seen_by_all, seen_by_all])
    # kf 1 stays (8 of 10); kf 2 goes; then points 8, 9 have 2 other observers left: kf 3 stays
    assert [k.id for k in lm.cull_redundant_keyframes(m, 0.9, 3)] == [2]
    assert lm.cull_redundant_keyframes(_map([seen_by_all] * 5), 0.0, 3) == []  # off


@pytest.mark.parametrize("key, value", [
    ("keyframe_reference", "oldest"), ("keyframe_weak_ratio", 1.5), ("keyframe_tracked_ratio", -0.1),
    ("keyframe_cull_redundancy", 2.0), ("keyframe_busy_frames", -1), ("keyframe_cull_observers", 0),
    ("keyframe_reference_observations", 0), ("keyframe_max_frames", 0),
])
def test_bad_policy_setting_is_a_config_error_naming_it(key, value):
    with pytest.raises(ConfigError, match=f"mapping.{key}"):
        config_from_dict({"mapping": {key: value}}, "vo.yaml")


# ------------------------------------------------------------------------------ end to end
def _world(frames, seed, still=None):
    """The oracle world; `still` = (first, last): the camera holds frame `first`'s pose until `last`,
    then goes on along the trajectory from `first` on."""
    w = GeometricWorld(frames + (0 if still is None else still[1] - still[0]), seed=seed)
    if still is not None:
        a, b = still
        T = w.T_wc.copy()
        T[a:b] = w.T_wc[a]
        T[b:] = w.T_wc[a:a + len(T) - b]
        w.T_wc = T[:frames]
        w.timestamps = w.timestamps[:frames]
    return w


def _run(world, mapping):
    """(keyframe frame indices in insertion order, r_rel deg/frame, the host) over every frame."""
    seq = geometric_sequence(world)
    vo = VisualOdometry(seq.camera, config_from_dict({"frontend": {"num_features": 250}, "mapping": mapping}),
                        tracker=OracleTracker(world, "anisotropic"))
    for i in range(len(seq)):
        vo.process(seq[i])
    vo.finish()
    kfs = sorted(vo.pop_keyframes())
    _, T, idx = vo.trajectory
    return [k[1] for k in kfs], rpe(seq.groundtruth[idx], T)["r_rel"]["mean"], vo


def test_still_camera_inserts_keyframes_only_at_max_frames():
    # frames 30-59 still: the tracked points and the baseline stay, so only keyframe_max_frames (5) inserts
    kfs, r, vo = _run(_world(70, 0, still=(30, 60)), {**ORB, "keyframe_max_frames": 5, "keyframe_cull_redundancy": 0.0})
    inside = [i for i in kfs if 31 <= i < 60]
    assert np.all(np.diff(inside) == 5) and len(inside) >= 5
    assert len(vo.trajectory[2]) == 70 and r < 0.1  # the oracle's noise allows ~0.05 deg (test_vo_run.py)


def test_fast_motion_inserts_keyframes_before_max_frames_and_busy_defers_them():
    counts = {0: 0, 2: 0}
    for seed in (0, 1):
        for busy in (0, 2):
            kfs, r, _ = _run(GeometricWorld(30, seed=seed, motion="aggressive"),
                             {**ORB, "keyframe_max_frames": 30, "keyframe_busy_frames": busy})
            counts[busy] += len(kfs)
            # max frames alone would give only the initial two: the ratio and baseline tests fire
            assert len(kfs) >= 4 and r < 0.3
            if busy:  # after the initial two, no keyframe within `busy` frames of the last one
                assert np.diff(kfs[1:]).min() > busy
    assert counts[2] < counts[0]


def test_culling_removes_redundant_keyframes_and_the_ba_still_converges():
    # a still segment with a keyframe every 3 frames: keyframes that see the same points as the others
    still = {**ORB, "keyframe_max_frames": 3}
    kfs, r, vo = _run(_world(50, 1, still=(20, 45)), still)
    _, r_off, off = _run(_world(50, 1, still=(20, 45)), {**still, "keyframe_cull_redundancy": 0.0})
    assert vo.counters["keyframes_culled"] >= 3 and "keyframes_culled" not in off.counters
    assert len(kfs) == vo.counters["keyframes"] + 2  # + the initial two; culled ones still written, with their poses
    assert len(vo.trajectory[2]) == 50 and r < 0.1 and r < 1.5 * r_off


def test_policy_keeps_the_pipelined_output_that_of_the_synchronous_host():
    # the oracle ignores the search centres (test_vo_pipelined.py): the trajectories must be equal
    cfg = {**ORB, "keyframe_busy_frames": 1, "keyframe_max_frames": 4}
    kfs, _, sync = _run(_world(60, 1, still=(20, 40)), cfg)
    kfs_p, _, pipelined = _run(_world(60, 1, still=(20, 40)), {**cfg, "pipelined_ba": True, "ba_worker": "thread"})
    assert kfs_p == kfs and pipelined.counters["keyframes_culled"] == sync.counters["keyframes_culled"] >= 1
    np.testing.assert_array_equal(pipelined.trajectory[1], sync.trajectory[1])
