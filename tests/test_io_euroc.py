"""EuRoC loader on the shared V1_01 clip; evo reads the ground truth independently."""
import numpy as np
import pytest
from evo.tools import file_interface

from conftest import data_path
from momentba_plugin.errors import DatasetError
from momentba_plugin.io import detect_format, load_sequence
from momentba_plugin.io.trajectory import write_tum

# mav0/cam0/sensor.yaml (values as printed in the file)
INTRINSICS = (458.654, 457.296, 367.215, 248.375)
DIST = (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
T_BS_TRANSLATION = np.array([-0.0216401454975, -0.064676986768, 0.00981073058949])
T_BS_FIRST_ROW = np.array([0.0148655429818, -0.999880929698, 0.00414029679422])


@pytest.fixture(scope="module")
def euroc():
    return load_sequence(data_path("euroc_V1_01_micro"))


def _evo_body_poses_at(t_frames, max_diff=0.005):
    """Body poses nearest to each frame by brute force over evo's reading of the TUM file."""
    traj = file_interface.read_tum_trajectory_file(
        str(data_path("euroc_V1_01_micro", "mav0", "state_groundtruth_estimate0", "groundtruth_tum.txt")))
    gaps = np.abs(t_frames[:, None] - traj.timestamps[None, :])
    nearest = gaps.argmin(axis=1)
    ok = gaps[np.arange(len(t_frames)), nearest] <= max_diff
    return np.array(traj.poses_se3)[nearest], ok, traj


def test_frames_timestamps_and_camera(euroc):
    root = data_path("euroc_V1_01_micro")
    assert detect_format(root) == "euroc" and euroc.format == "euroc"
    assert len(euroc) == 95
    cam = euroc.camera
    assert (cam.width, cam.height) == (752, 480)
    assert cam.params == INTRINSICS and cam.model == "radtan" and cam.dist == DIST
    # timestamps are the nanosecond file names
    names = np.array([int(p.rsplit("/", 1)[1][:-4]) for p in euroc.image_paths])
    np.testing.assert_allclose(euroc.timestamps, names / 1e9, rtol=0, atol=1e-6)
    assert np.all(np.diff(euroc.timestamps) > 0.049) and np.all(np.diff(euroc.timestamps) < 0.051)  # 20 Hz
    frame = euroc[0]
    assert frame.image.shape == (480, 752) and frame.image.dtype == np.uint8


def test_mav0_path_is_accepted(euroc):
    seq = load_sequence(data_path("euroc_V1_01_micro", "mav0"))
    assert seq.name == euroc.name and len(seq) == 95
    np.testing.assert_array_equal(seq.groundtruth, euroc.groundtruth)


def test_groundtruth_covers_the_last_74_frames(euroc):
    valid = euroc.groundtruth_valid
    assert valid.sum() == 74 and valid[-74:].all() and not valid[:-74].any()
    assert np.isnan(euroc.groundtruth[~valid]).all()
    _, ok, _ = _evo_body_poses_at(euroc.timestamps)
    np.testing.assert_array_equal(valid, ok)


def test_camera_stands_still(euroc):
    positions = euroc.groundtruth[euroc.groundtruth_valid][:, :3, 3]
    assert np.linalg.norm(positions - positions[0], axis=1).max() < 0.005


def test_T_BS_carries_body_to_camera(euroc):
    T_BS = euroc.extra["T_BS"]
    np.testing.assert_allclose(T_BS[:3, 3], T_BS_TRANSLATION, rtol=0, atol=1e-12)
    np.testing.assert_allclose(T_BS[0, :3], T_BS_FIRST_ROW, rtol=0, atol=1e-12)
    T_WB, ok, _ = _evo_body_poses_at(euroc.timestamps)
    T_WC = euroc.groundtruth[ok]
    R_WB, p_WB = T_WB[ok][:, :3, :3], T_WB[ok][:, :3, 3]
    # camera position = body position + body rotation applied to the camera's offset in the body
    np.testing.assert_allclose(T_WC[:, :3, 3] - p_WB, (R_WB @ T_BS_TRANSLATION[:, None])[..., 0], atol=1e-9)
    assert np.linalg.norm(T_WC[:, :3, 3] - p_WB, axis=1) == pytest.approx(np.linalg.norm(T_BS_TRANSLATION))
    np.testing.assert_allclose(T_WC[:, :3, :3], R_WB @ T_BS[:3, :3], atol=1e-9)


def _euroc_copy(tmp_path, gt_name=None, gt_text=None):
    """mav0 with the shared cam0 (symlinked) and a ground-truth file of our own (or none)."""
    mav0 = tmp_path / "seq" / "mav0"
    mav0.mkdir(parents=True)
    (mav0 / "cam0").symlink_to(data_path("euroc_V1_01_micro", "mav0", "cam0"))
    if gt_name is not None:
        (mav0 / "state_groundtruth_estimate0").mkdir()
        (mav0 / "state_groundtruth_estimate0" / gt_name).write_text(gt_text)
    return tmp_path / "seq"


def test_euroc_csv_groundtruth_gives_the_same_poses(tmp_path, euroc):
    """The same body poses written as EuRoC csv (ns, p, q w-first) load to the same camera poses."""
    _, _, traj = _evo_body_poses_at(euroc.timestamps)
    t, q_wxyz = traj.timestamps, traj.orientations_quat_wxyz
    ns = np.round(t * 1e9).astype(np.int64)
    rows = [f"{n}," + ",".join(f"{v:.17g}" for v in np.r_[p, q]) + ",0,0,0"
            for n, p, q in zip(ns, traj.positions_xyz, q_wxyz)]
    seq = load_sequence(_euroc_copy(tmp_path, "data.csv", "#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z,v,v,v\n"
                                    + "\n".join(rows) + "\n"))
    assert seq.extra["gt_source"].endswith("data.csv")
    np.testing.assert_array_equal(seq.groundtruth_valid, euroc.groundtruth_valid)
    v = euroc.groundtruth_valid
    np.testing.assert_allclose(seq.groundtruth[v], euroc.groundtruth[v], atol=1e-9)


def test_no_groundtruth_folder(tmp_path):
    seq = load_sequence(_euroc_copy(tmp_path))
    assert seq.groundtruth is None and len(seq) == 95


def test_groundtruth_that_does_not_associate(tmp_path, euroc):
    T = euroc.groundtruth[euroc.groundtruth_valid]
    t = euroc.timestamps[euroc.groundtruth_valid] + 1000.0  # a clock 1000 s off
    root = _euroc_copy(tmp_path, "groundtruth_tum.txt", "")
    write_tum(root / "mav0" / "state_groundtruth_estimate0" / "groundtruth_tum.txt", t, T)
    with pytest.raises(DatasetError, match=r"groundtruth_tum.txt does not associate with any frame within 0.005 s"):
        load_sequence(root)


def test_missing_camera_folder(tmp_path):
    with pytest.raises(DatasetError, match="cam1"):
        load_sequence(data_path("euroc_V1_01_micro"), camera="cam1")
