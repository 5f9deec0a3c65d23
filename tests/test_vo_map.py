"""VO map bookkeeping (culling rules, covisibility, memory bound) and the YAML config."""
import numpy as np
import pytest

from momentba_plugin.errors import ConfigError
from momentba_plugin.vo.config import VOConfig, config_from_dict, load_config
from momentba_plugin.vo.local_mapping import local_window
from momentba_plugin.vo.map import Map


def _kf(m, frame, track_ids, point_ids):
    n = len(track_ids)
    eye = np.broadcast_to(np.eye(2), (n, 2, 2))
    return m.add_keyframe(frame, frame * 0.1, np.eye(4), np.asarray(track_ids), np.zeros((n, 2)), eye, eye,
                          np.asarray(point_ids))


def test_culling_found_ratio_few_observations_and_orphans():
    m = Map(max_keyframes=30)
    ids = m.points.add(np.ones((4, 3)), 0, np.zeros((4, 3)))
    # point 0: 3 observations, well found; 1: found ratio 1/10; 2: 2 observations, created at kf 0;
    # 3: observed by no keyframe and carried by no track
    _kf(m, 0, [0, 1, 2], [ids[0], ids[1], ids[2]])
    _kf(m, 1, [0, 1, 2], [ids[0], ids[1], ids[2]])
    _kf(m, 2, [0, 1], [ids[0], ids[1]])
    m.points.count(np.array([ids[1]] * 9), np.zeros(9, bool))
    removed = m.cull_points(newest_kf_id=2, found_ratio=0.25, live_point_ids=np.array([], np.int64))
    assert sorted(removed.tolist()) == [ids[1], ids[2], ids[3]]
    assert m.points.id.tolist() == [ids[0]]
    assert all(not np.isin(kf.point_id, removed).any() for kf in m.keyframe_list())


def test_recent_points_and_tracked_orphans_survive():
    m = Map(max_keyframes=30)
    ids = m.points.add(np.ones((2, 3)), 1, np.zeros((2, 3)))
    _kf(m, 0, [0], [ids[0]])
    _kf(m, 1, [0], [ids[0]])
    removed = m.cull_points(newest_kf_id=2, found_ratio=0.25, live_point_ids=np.array([ids[1]]))
    assert removed.size == 0  # created one keyframe ago; the orphan is carried by a live track


def test_forget_old_keyframes_bounds_memory():
    m = Map(max_keyframes=5)
    for i in range(12):
        _kf(m, i, np.arange(100), np.full(100, -1))
    dropped = m.forget_old_keyframes()
    assert [kf.frame_index for kf in dropped] == list(range(7))
    assert len(m.keyframes) == 5 and m.newest.frame_index == 11


def test_covisibility_and_local_window_gauge():
    m = Map(max_keyframes=30)
    ids = m.points.add(np.ones((6, 3)), 0, np.zeros((6, 3)))
    _kf(m, 0, [0, 1, 2], ids[:3])        # shares 1 point with the newest
    _kf(m, 1, [1, 2, 3, 4], ids[1:5])    # shares 3
    newest = _kf(m, 2, [2, 3, 4, 5], ids[2:6])
    assert m.covisibility(newest) == {0: 1, 1: 3}
    cfg = VOConfig().mapping
    cfg.window = 2
    free, fixed, local = local_window(m, newest, cfg)
    # window = newest + best covisible (kf 1); kf 0 sees local points and is fixed; the gauge needs 2
    # fixed poses, so the oldest window keyframe is fixed too and only the newest stays free
    assert [k.id for k in free] == [2] and [k.id for k in fixed] == [0, 1]
    assert local.tolist() == sorted(ids[1:6].tolist())


# ------------------------------------------------------------------------------------ config
def test_config_defaults_and_yaml_round_trip(tmp_path):
    p = tmp_path / "vo.yaml"
    p.write_text("frontend:\n  kind: orb\n  num_features: 500\nmapping:\n  window: 7\n  keyframe_baseline_ratio: 1\n")
    cfg = load_config(p)
    assert cfg.frontend.kind == "orb" and cfg.frontend.num_features == 500
    assert cfg.mapping.window == 7 and cfg.mapping.keyframe_baseline_ratio == 1.0
    assert cfg.tracking == VOConfig().tracking


@pytest.mark.parametrize("text, words", [
    ("mapping:\n  windw: 5\n", ["mapping.windw", "vo.yaml"]),
    ("mappin:\n  window: 5\n", ["mappin", "vo.yaml"]),
    ("mapping:\n  window: ten\n", ["mapping.window", "int"]),
    ("frontend:\n  kind: sift\n", ["frontend.kind", "sift", "vo.yaml"]),
    ("mapping:\n  window: 0\n", ["mapping.window", "vo.yaml"]),
    ("frontend:\n  calibration: {reference_px2: 0}\n", ["frontend.calibration.reference_px2", "vo.yaml"]),
    ("mapping: [1, 2]\n", ["mapping"]),
    ("a: [unclosed\n", ["vo.yaml", "YAML"]),
])
def test_bad_config_names_key_and_file(tmp_path, text, words):
    p = tmp_path / "vo.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    for w in words:
        assert w in str(exc.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")


def test_with_frontend_override():
    cfg = config_from_dict({"frontend": {"kind": "orb"}}).with_frontend(None, "constant")
    assert cfg.frontend.kind == "orb" and cfg.frontend.covariance == "constant"


def test_shipped_eval_configs_load():
    from pathlib import Path

    configs = sorted((Path(__file__).resolve().parents[1] / "eval" / "configs").glob("*.yaml"))
    assert configs
    for p in configs:
        load_config(p)
    assert load_config(configs[[p.name for p in configs].index("default.yaml")]) == VOConfig()


def _random_map(seed=0, n_kf=8, n_pts=60):
    """Keyframes at random poses observing random subsets of points (some rows without a point)."""
    from momentba_plugin.geometry.lie import se3_exp

    rng = np.random.default_rng(seed)
    m = Map(max_keyframes=30)
    pids = m.points.add(rng.normal(size=(n_pts, 3)) + [0, 0, 5], 0, np.zeros((n_pts, 3)))
    for k in range(n_kf):
        rows = np.sort(rng.choice(n_pts + 20, size=40, replace=False))  # track ids; >= n_pts: no point
        kf = _kf(m, k, rows, np.where(rows < n_pts, pids[np.minimum(rows, n_pts - 1)], -1))
        kf.T_cw = se3_exp(rng.normal(scale=0.2, size=6))
    return m


def test_vectorised_covisibility_normals_and_removal_equal_per_keyframe_loops():
    m = _random_map()
    kfs = m.keyframe_list()
    kf = kfs[3]
    mine = set(kf.point_id[kf.point_id >= 0].tolist())
    want = {o.id: sum(int(p) in mine for p in o.point_id) for o in kfs if o.id != kf.id}
    assert m.covisibility(kf) == {i: n for i, n in want.items() if n}
    # normals: mean unit direction from the observing keyframes' centres, point by point
    m.update_normals(m.points.id)
    for j, pid in enumerate(m.points.id):
        dirs = [m.points.xyz[j] - o.centre for o in kfs if pid in o.point_id]
        if not dirs:
            continue
        mean = np.sum([d / np.linalg.norm(d) for d in dirs], axis=0)
        np.testing.assert_allclose(m.points.normal[j], mean / np.linalg.norm(mean), atol=1e-12)
    gone = m.points.id[::3]
    m.remove_points(gone)
    assert not any(np.isin(o.point_id, gone).any() for o in kfs)
    assert all(np.isin(o.point_id[o.point_id >= 0], m.points.id).all() for o in kfs)
