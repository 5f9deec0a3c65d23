"""Trajectory files and timestamp association, checked against evo (an independent reader)."""
import numpy as np
import pytest
from evo.core import sync
from evo.core.trajectory import PoseTrajectory3D
from evo.tools import file_interface

from conftest import data_path
from momentba_plugin.errors import DatasetError, GeometryError
from momentba_plugin.geometry.lie import make_pose, so3_exp
from momentba_plugin.io.trajectory import (
    TrajectoryWriter, associate, detect_trajectory_format, read_euroc_csv, read_kitti, read_trajectory,
    read_tum, write_kitti, write_tum)

SHARED_FILES = {
    "KITTI_00_gt.txt": "kitti", "KITTI_00_ORB.txt": "kitti", "KITTI_00_SPTAM.txt": "kitti",
    "fr2_desk_groundtruth.txt": "tum", "fr2_desk_ORB.txt": "tum", "freiburg1_xyz-groundtruth.txt": "tum",
    "freiburg1_xyz-rgbdslam.txt": "tum", "V102.txt": "tum", "V102_groundtruth.csv": "euroc",
}


def _evo_read(path, fmt):
    if fmt == "kitti":
        return None, np.array(file_interface.read_kitti_poses_file(str(path)).poses_se3)
    traj = (file_interface.read_tum_trajectory_file(str(path)) if fmt == "tum"
            else file_interface.read_euroc_csv_trajectory(str(path)))
    return traj.timestamps, np.array(traj.poses_se3)


def _random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return make_pose(so3_exp(rng.normal(size=(n, 3)) * 1.5), rng.normal(size=(n, 3)) * 10)


@pytest.mark.parametrize("name", sorted(SHARED_FILES))
def test_readers_match_evo_on_shared_trajectories(name):
    path = data_path("trajectories", name)
    fmt = SHARED_FILES[name]
    assert detect_trajectory_format(path) == fmt
    t, T = read_trajectory(path)
    t_evo, T_evo = _evo_read(path, fmt)
    assert T.shape == T_evo.shape and T.dtype == np.float64
    np.testing.assert_allclose(T, T_evo, atol=1e-12)
    if fmt == "kitti":
        assert t is None
    else:
        np.testing.assert_array_equal(t, t_evo)


def test_explicit_format_readers_agree_with_auto():
    path = data_path("trajectories", "V102_groundtruth.csv")
    t, T = read_euroc_csv(path)
    t2, T2 = read_trajectory(path, format="euroc")
    np.testing.assert_array_equal(t, t2)
    np.testing.assert_array_equal(T, T2)


def test_tum_round_trip(tmp_path):
    T = _random_poses(50)
    t = 1.4e9 + np.cumsum(np.random.default_rng(1).uniform(0.01, 0.1, 50))
    write_tum(tmp_path / "a.txt", t, T)
    t2, T2 = read_tum(tmp_path / "a.txt")
    np.testing.assert_allclose(t2, t, rtol=0, atol=1e-6)  # %.9f s written; float64 at 1.4e9 s ~ 2e-7
    np.testing.assert_allclose(T2, T, atol=1e-12)
    # evo reads what we write to the same poses
    np.testing.assert_allclose(np.array(file_interface.read_tum_trajectory_file(str(tmp_path / "a.txt")).poses_se3),
                               T, atol=1e-12)


def test_kitti_round_trip(tmp_path):
    T = _random_poses(30, seed=2)
    write_kitti(tmp_path / "k.txt", T)
    np.testing.assert_allclose(read_kitti(tmp_path / "k.txt"), T, atol=1e-12)
    _, T2 = read_trajectory(tmp_path / "k.txt")
    np.testing.assert_allclose(T2, T, atol=1e-12)


def test_writer_flushes_every_line(tmp_path):
    T = _random_poses(5, seed=3)
    path = tmp_path / "traj.txt"
    writer = TrajectoryWriter(path)
    for i in range(3):
        writer.write(float(i), T[i])
    # still open: the lines must already be on disk (a crash now keeps them)
    t, T_read = read_tum(path)
    np.testing.assert_array_equal(t, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(T_read, T[:3], atol=1e-12)
    writer.write(3.0, T[3])
    writer.close()
    assert len(read_tum(path)[0]) == 4


def test_kitti_writer(tmp_path):
    T = _random_poses(4, seed=4)
    with TrajectoryWriter(tmp_path / "k.txt", format="kitti") as w:
        for Ti in T:
            w.write(0.0, Ti)
    np.testing.assert_allclose(read_kitti(tmp_path / "k.txt"), T, atol=1e-12)


def test_writer_rejects_nan_pose(tmp_path):
    T = np.eye(4)
    T[0, 3] = np.nan
    with TrajectoryWriter(tmp_path / "t.txt") as w:
        with pytest.raises(GeometryError):
            w.write(0.0, T)
    with pytest.raises(GeometryError):
        write_tum(tmp_path / "u.txt", [0.0], T[None])
    with pytest.raises(DatasetError, match="format"):
        TrajectoryWriter(tmp_path / "v.txt", format="euroc")


# ---------------------------------------------------------------------------------------- association
def _evo_pairs(t_ref, t_est, max_diff, offset):
    """Timestamps of evo's associated pairs."""
    def traj(t):
        n = len(t)
        return PoseTrajectory3D(np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), np.asarray(t, float))
    a, b = sync.associate_trajectories(traj(t_ref), traj(t_est), max_diff=max_diff, offset_2=offset)
    return a.timestamps, b.timestamps


@pytest.mark.parametrize("ref,est", [("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),
                                     ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
                                     ("V102_groundtruth.csv", "V102.txt")])
@pytest.mark.parametrize("max_diff,offset", [(0.01, 0.0), (0.02, 0.0), (0.003, 0.0), (0.01, 0.05)])
def test_associate_matches_evo_on_shared_pairs(ref, est, max_diff, offset):
    t_ref, _ = read_trajectory(data_path("trajectories", ref))
    t_est, _ = read_trajectory(data_path("trajectories", est))
    i_ref, i_est = associate(t_ref, t_est, max_diff=max_diff, offset=offset)
    e_ref, e_est = _evo_pairs(t_ref, t_est, max_diff, offset)
    np.testing.assert_array_equal(t_ref[i_ref], e_ref)
    np.testing.assert_array_equal(t_est[i_est], e_est)
    assert len(i_ref) > 0


@pytest.mark.parametrize("seed", range(20))
def test_associate_matches_evo_on_random_stamps(seed):
    rng = np.random.default_rng(seed)
    n_ref, n_est = rng.integers(1, 60, size=2)
    # quantised stamps create exact ties and exact max_diff distances
    t_ref = np.sort(rng.integers(0, 200, n_ref)) * 0.005
    t_est = np.sort(rng.integers(0, 200, n_est)) * 0.005 + rng.choice([0.0, 0.0025, 0.3])
    max_diff, offset = float(rng.choice([0.0, 0.005, 0.01, 0.05])), float(rng.choice([0.0, -0.01, 0.02]))
    try:
        e_ref, e_est = _evo_pairs(t_ref, t_est, max_diff, offset)
    except sync.SyncException:
        with pytest.raises(DatasetError):
            associate(t_ref, t_est, max_diff, offset)
        return
    i_ref, i_est = associate(t_ref, t_est, max_diff, offset)
    np.testing.assert_array_equal(t_ref[i_ref], e_ref)
    np.testing.assert_array_equal(t_est[i_est], e_est)


def test_associate_nearest_and_tolerance():
    i_ref, i_est = associate([0.0, 1.0, 2.0, 3.0], [0.004, 1.02, 2.999], max_diff=0.01)
    np.testing.assert_array_equal(i_ref, [0, 3])
    np.testing.assert_array_equal(i_est, [0, 2])


def test_associate_raises_when_nothing_matches():
    with pytest.raises(DatasetError, match="no timestamps associate"):
        associate([0.0, 0.1, 0.2], [5.0, 5.1], max_diff=0.01)


# ---------------------------------------------------------------------------------------- bad files
GOOD = "1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n3.0 2 0 0 0 0 0 1\n"


def _write(tmp_path, text, name="t.txt"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("bad_line,message", [
    ("2.0 1 0 0 0 0 1", "7 fields, expected 8"),
    ("2.0 1 0 zero 0 0 0 1", "not a number"),
    ("2.0 nan 0 0 0 0 0 1", "NaN or infinite"),
    ("2.0 1 0 inf 0 0 0 1", "NaN or infinite"),
    ("2.0 1 0 0 0 0 0 0", "zero quaternion"),
    ("2.0 1 0 0 0 0 0 2", "norm 2 is not 1"),
    ("0.5 1 0 0 0 0 0 1", "earlier than the previous"),
])
def test_tum_errors_name_file_and_line(tmp_path, bad_line, message):
    lines = GOOD.splitlines()
    lines[1] = bad_line
    p = _write(tmp_path, "# comment\n\n" + "\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as err:
        read_tum(p)
    assert f"{p}:4:" in str(err.value)  # comment and blank line count: the bad row is line 4
    assert message in str(err.value)


def test_a_garbage_field_is_shown_shortened(tmp_path):
    """A row overwritten with binary garbage (a file two writers shared) names the file, the line
    and the first bad field cut to 40 characters, not kilobytes of it."""
    lines = GOOD.splitlines()
    lines[1] = "\x00" * 5000 + "2.0 1 0 0 0 0 0 1"
    p = _write(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as err:
        read_tum(p)
    text = str(err.value)
    assert f"{p}:2:" in text and "not a number" in text and "(5003 characters)" in text
    assert len(text) < len(str(p)) + 400


def test_small_quaternion_deviation_is_normalised(tmp_path):
    p = _write(tmp_path, "1.0 0 0 0 0 0 0.001 1.0003\n")
    _, T = read_tum(p)
    R = T[0, :3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_kitti_errors(tmp_path):
    good = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])
    skewed = " ".join(["1", "0.5", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])
    p = _write(tmp_path, f"{good}\n{skewed}\n")
    with pytest.raises(DatasetError, match=rf"{p}:2: rotation part is not orthonormal"):
        read_kitti(p)
    p = _write(tmp_path, f"{good}\n{good} 1\n", "k2.txt")
    with pytest.raises(DatasetError, match=rf"{p}:2: .*13 fields, expected 12"):
        read_kitti(p)


def test_missing_empty_and_unknown(tmp_path):
    with pytest.raises(DatasetError, match="not found: .*nope.txt"):
        read_tum(tmp_path / "nope.txt")
    p = _write(tmp_path, "# only a comment\n")
    with pytest.raises(DatasetError, match="no data rows"):
        read_trajectory(p)
    p = _write(tmp_path, "1 2 3 4 5\n", "five.txt")
    with pytest.raises(DatasetError, match=rf"{p}:1: cannot tell the trajectory format"):
        read_trajectory(p)
    with pytest.raises(DatasetError, match="unknown trajectory format"):
        read_trajectory(p, format="g2o")


def test_euroc_csv_errors(tmp_path):
    header = "#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z\n"
    p = _write(tmp_path, header + "1000000000,0,0,0,1,0,0,0\n2000000000,0,0\n", "gt.csv")
    with pytest.raises(DatasetError, match=rf"{p}:3: .*3 fields, expected 8"):
        read_euroc_csv(p)
    p = _write(tmp_path, header + "1000000000,0,0,0,1,0,0,0\n2000000000,0,0,0,0,0,0,0\n", "gt2.csv")
    with pytest.raises(DatasetError, match=rf"{p}:3: zero quaternion"):
        read_euroc_csv(p)
