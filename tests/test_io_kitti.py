"""KITTI odometry loader on the shared clip (README facts and evo as references)."""
import shutil

import cv2
import numpy as np
import pytest
from evo.tools import file_interface

from conftest import data_path
from momentba_plugin.errors import DatasetError
from momentba_plugin.io import detect_format, load_sequence

# The calibration KITTI gives sequences 04-12 (data README).
FX, CX, CY = 707.0912, 601.8873, 183.1104


@pytest.fixture(scope="module")
def kitti():
    return load_sequence(data_path("kitti_odometry"))


def test_frames_camera_and_resolution(kitti):
    root = data_path("kitti_odometry")
    assert detect_format(root) == "kitti" and kitti.format == "kitti" and kitti.name == "S1"
    assert len(kitti) == 51
    first = cv2.imread(str(root / "sequences/S1/image_0/000000.png"), cv2.IMREAD_UNCHANGED)
    assert first.shape == (370, 1226)
    cam = kitti.camera
    assert (cam.width, cam.height) == (1226, 370)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (FX, FX, CX, CY)
    assert cam.model == "none"


def test_timestamps_default_to_10_hz(kitti):
    np.testing.assert_allclose(kitti.timestamps, np.arange(51) * 0.1)
    assert "10 Hz" in kitti.extra["timestamps_source"]


def test_groundtruth_matches_evo_first_identity_and_length(kitti):
    evo_path = file_interface.read_kitti_poses_file(str(data_path("kitti_odometry", "poses", "S1.txt")))
    np.testing.assert_allclose(kitti.groundtruth, np.array(evo_path.poses_se3), atol=1e-12)
    np.testing.assert_allclose(kitti.groundtruth[0], np.eye(4), atol=1e-9)
    assert kitti.groundtruth_valid.all()
    length = np.linalg.norm(np.diff(kitti.groundtruth[:, :3, 3], axis=0), axis=1).sum()
    assert 55.0 < length < 65.0  # "drives about 60 m"
    assert length == pytest.approx(evo_path.path_length, rel=1e-12)
    # almost straight ahead: the camera's z (forward) axis carries nearly all the motion
    t = kitti.groundtruth[-1, :3, 3]
    assert t[2] > 0.99 * np.linalg.norm(t)


def test_lazy_frames(kitti):
    frame = kitti[3]
    assert frame.index == 3 and frame.timestamp == pytest.approx(0.3)
    assert frame.image.dtype == np.uint8 and frame.image.shape == (370, 1226)
    assert frame.path.endswith("000003.png") and frame.depth is None
    ref = cv2.imread(frame.path, cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(frame.image, ref)
    assert kitti[-1].index == 50


def test_sequence_folder_and_option_give_the_same(kitti):
    direct = load_sequence(data_path("kitti_odometry", "sequences", "S1"))
    named = load_sequence(data_path("kitti_odometry"), format="kitti", sequence="S1")
    for seq in (direct, named):
        np.testing.assert_array_equal(seq.groundtruth, kitti.groundtruth)
        assert seq.image_paths == kitti.image_paths
    with pytest.raises(DatasetError, match="sequences/S7"):
        load_sequence(data_path("kitti_odometry"), sequence="S7")


def _copy_sequence(tmp_path, poses_text=None):
    src = data_path("kitti_odometry")
    seq = tmp_path / "sequences" / "S1"
    seq.mkdir(parents=True)
    (seq / "image_0").symlink_to(src / "sequences" / "S1" / "image_0")
    shutil.copy(src / "sequences" / "S1" / "calib.txt", seq / "calib.txt")
    if poses_text is not None:
        (tmp_path / "poses").mkdir()
        (tmp_path / "poses" / "S1.txt").write_text(poses_text)
    return tmp_path


def test_without_poses_no_groundtruth(tmp_path):
    seq = load_sequence(_copy_sequence(tmp_path))
    assert seq.groundtruth is None and not seq.groundtruth_valid.any()


def test_fewer_poses_than_frames_pads_with_nan(tmp_path):
    lines = data_path("kitti_odometry", "poses", "S1.txt").read_text().splitlines()
    seq = load_sequence(_copy_sequence(tmp_path, "\n".join(lines[:40]) + "\n"))
    assert seq.groundtruth_valid.sum() == 40 and not seq.groundtruth_valid[40:].any()


def test_more_poses_than_frames_is_an_error(tmp_path):
    lines = data_path("kitti_odometry", "poses", "S1.txt").read_text().splitlines()
    root = _copy_sequence(tmp_path, "\n".join(lines + lines[:3]) + "\n")
    with pytest.raises(DatasetError, match=r"S1.txt has 54 poses but the sequence has only 51 images"):
        load_sequence(root)


def test_times_file_is_used(tmp_path):
    root = _copy_sequence(tmp_path)
    times = np.arange(51) * 0.1037
    np.savetxt(root / "sequences" / "S1" / "times.txt", times)
    np.testing.assert_allclose(load_sequence(root).timestamps, times)
    np.savetxt(root / "sequences" / "S1" / "times.txt", times[:50])
    with pytest.raises(DatasetError, match="times.txt has 50 timestamps for 51 images"):
        load_sequence(root)


def test_calib_without_p0_row(tmp_path):
    root = _copy_sequence(tmp_path)
    (root / "sequences" / "S1" / "calib.txt").write_text("P1: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match=r"calib.txt has no 'P0:' row"):
        load_sequence(root)
