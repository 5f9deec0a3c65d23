"""Bad sequences: each problem is a DatasetError (or ConfigError for bad options) naming the file.

Broken copies are built in tmp_path from symlinks and small copies of the shared data; the shared
folder itself is never modified.
"""
import shutil

import numpy as np
import pytest

from conftest import data_path
from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.io import detect_format, load_sequence


def _tartan_copy(tmp_path, n=4, pose_lines=None):
    """TartanAir folder with n frames: images copied (so they can be broken), poses as given."""
    src = data_path("tartanair_hospital_P000")
    root = tmp_path / "tartan"
    (root / "image_left").mkdir(parents=True)
    for i in range(n):
        shutil.copy(src / "image_left" / f"{i:06d}_left.png", root / "image_left")
    lines = (src / "pose_left.txt").read_text().splitlines()[:n] if pose_lines is None else pose_lines
    (root / "pose_left.txt").write_text("\n".join(lines) + "\n")
    return root


def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match=rf"sequence folder not found: {tmp_path / 'nowhere'}"):
        load_sequence(tmp_path / "nowhere")


def test_a_file_is_not_a_sequence(tmp_path):
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(DatasetError, match=r"expected a sequence folder .*x.txt"):
        load_sequence(tmp_path / "x.txt")


def test_unknown_layout(tmp_path):
    (tmp_path / "notes.txt").write_text("nothing here")
    with pytest.raises(DatasetError, match=rf"unknown dataset layout in {tmp_path}"):
        detect_format(tmp_path)
    with pytest.raises(DatasetError, match="image_left/"):  # the message says what was looked for
        load_sequence(tmp_path)


def test_shared_trajectories_folder_is_no_sequence():
    with pytest.raises(DatasetError, match="unknown dataset layout"):
        load_sequence(data_path("trajectories"))


def test_corrupt_image_fails_when_read_naming_it(tmp_path):
    root = _tartan_copy(tmp_path)
    bad = root / "image_left" / "000002_left.png"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    seq = load_sequence(root)  # lazy: loading reads only the first image
    seq[1]
    with pytest.raises(DatasetError, match=rf"cannot be decoded .*{bad}"):
        seq[2]


def test_corrupt_first_image_fails_at_load(tmp_path):
    root = _tartan_copy(tmp_path)
    (root / "image_left" / "000000_left.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=r"000000_left.png"):
        load_sequence(root)


def test_image_removed_after_loading(tmp_path):
    root = _tartan_copy(tmp_path)
    seq = load_sequence(root)
    (root / "image_left" / "000003_left.png").unlink()
    with pytest.raises(DatasetError, match=r"image not found: .*000003_left.png"):
        seq[3]


def test_missing_image_listed_in_euroc_csv(tmp_path):
    src = data_path("euroc_V1_01_micro", "mav0", "cam0")
    cam0 = tmp_path / "seq" / "mav0" / "cam0"
    cam0.mkdir(parents=True)
    shutil.copy(src / "sensor.yaml", cam0)
    (cam0 / "data").mkdir()
    rows = (src / "data.csv").read_text().splitlines()
    for row in rows[1:4]:
        (cam0 / "data" / row.split(",")[1]).symlink_to(src / "data" / row.split(",")[1])
    missing = rows[4].split(",")[1]
    (cam0 / "data.csv").write_text("\n".join(rows[:5]) + "\n")
    with pytest.raises(DatasetError, match=rf"file listed in .*data.csv not found: .*{missing}"):
        load_sequence(tmp_path / "seq")


def test_malformed_pose_line_has_its_line_number(tmp_path):
    lines = data_path("tartanair_hospital_P000", "pose_left.txt").read_text().splitlines()[:4]
    lines[2] = lines[2].rsplit(" ", 1)[0]  # drop qw
    root = _tartan_copy(tmp_path, pose_lines=lines)
    with pytest.raises(DatasetError, match=rf"{root / 'pose_left.txt'}:3: .*6 fields, expected 7"):
        load_sequence(root)


def test_nan_pose(tmp_path):
    src = data_path("kitti_odometry")
    seq = tmp_path / "sequences" / "S1"
    seq.mkdir(parents=True)
    (seq / "image_0").symlink_to(src / "sequences" / "S1" / "image_0")
    shutil.copy(src / "sequences" / "S1" / "calib.txt", seq)
    lines = (src / "poses" / "S1.txt").read_text().splitlines()
    fields = lines[10].split()
    fields[7] = "nan"
    lines[10] = " ".join(fields)
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "S1.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"poses/S1.txt:11: pose has a NaN or infinite value"):
        load_sequence(tmp_path)


def test_timestamps_that_do_not_associate(tmp_path):
    root = _tartan_copy(tmp_path)
    (root / "camera.yaml").write_text("fx: 320\nfy: 320\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n")
    folder = tmp_path / "folder"
    (root / "image_left").rename(folder)
    (root / "camera.yaml").rename(folder / "camera.yaml")
    (folder / "groundtruth.txt").write_text("100.0 0 0 0 0 0 0 1\n100.1 0 0 0 0 0 0 1\n")  # frames at 0..0.3 s
    with pytest.raises(DatasetError, match=r"groundtruth.txt does not associate with any frame"):
        load_sequence(folder)


def test_bad_format_and_option():
    with pytest.raises(ConfigError, match="unknown sequence format 'rosbag'"):
        load_sequence(data_path("kitti_odometry"), format="rosbag")
    with pytest.raises(ConfigError, match=r"option\(s\) camera not accepted by the kitti loader"):
        load_sequence(data_path("kitti_odometry"), camera="cam0")


def test_wrong_format_forced(tmp_path):
    with pytest.raises(DatasetError, match="not a EuRoC folder"):
        load_sequence(data_path("kitti_odometry"), format="euroc")
    with pytest.raises(DatasetError, match=r"no images '\*_left.png' in .*image_left"):
        load_sequence(data_path("kitti_odometry"), format="tartanair")
    with pytest.raises(DatasetError, match=r"TUM image list not found: .*rgb.txt"):
        load_sequence(data_path("kitti_odometry"), format="tum")


def test_bad_sensor_yaml(tmp_path):
    src = data_path("euroc_V1_01_micro", "mav0", "cam0")
    cam0 = tmp_path / "mav0" / "cam0"
    cam0.mkdir(parents=True)
    (cam0 / "data").symlink_to(src / "data")
    shutil.copy(src / "data.csv", cam0)
    text = (src / "sensor.yaml").read_text()
    (cam0 / "sensor.yaml").write_text(text.replace("intrinsics: [458.654, 457.296,", "intrinsics: [458.654,"))
    with pytest.raises(DatasetError, match=r"sensor.yaml: field 'intrinsics' must be a list of 4 numbers"):
        load_sequence(tmp_path)
    (cam0 / "sensor.yaml").write_text(text.replace("radial-tangential", "kannala"))
    with pytest.raises(DatasetError, match=r"sensor.yaml: distortion_model 'kannala' not supported"):
        load_sequence(tmp_path)
    (cam0 / "sensor.yaml").write_text(text.replace("[752, 480]", "[640, 480]"))
    with pytest.raises(DatasetError, match=r"is 752x480 pixels but the camera says 640x480"):
        load_sequence(tmp_path)


def test_synthetic_detection(tmp_path):
    assert detect_format("synthetic:corridor:20") == "synthetic"
    for name in ("images", "labels", "depth"):
        (tmp_path / name).mkdir()
    (tmp_path / "camera.yaml").write_text("fx: 1\n")
    (tmp_path / "groundtruth.txt").write_text("")
    assert detect_format(tmp_path) == "synthetic"
    (tmp_path / "labels").rmdir()  # without labels it is a plain folder with a camera.yaml
    assert detect_format(tmp_path) == "folder"
