"""`momentba info` on every shared sequence folder, values checked against the data README / evo."""
import json

import numpy as np
import pytest
from evo.tools import file_interface

from conftest import data_path
from momentba_plugin.cli import main


def _info_json(capsys, *args):
    assert main(["info", "--json", *map(str, args)]) == 0
    return json.loads(capsys.readouterr().out)


def test_kitti(capsys):
    info = _info_json(capsys, data_path("kitti_odometry"))
    assert (info["format"], info["name"], info["frames"], info["width"], info["height"]) == ("kitti", "S1", 51, 1226, 370)
    assert info["camera"] == {"model": "none", "fx": 707.0912, "fy": 707.0912, "cx": 601.8873, "cy": 183.1104,
                              "distortion": []}
    evo_poses = file_interface.read_kitti_poses_file(str(data_path("kitti_odometry", "poses", "S1.txt")))
    gt = info["groundtruth"]
    assert gt["count"] == 51 and gt["span_s"] == pytest.approx(5.0)
    assert gt["path_length_m"] == pytest.approx(evo_poses.path_length, rel=1e-9)
    assert info["timestamps"] == {"first": 0.0, "last": pytest.approx(5.0)}


def test_euroc(capsys):
    info = _info_json(capsys, data_path("euroc_V1_01_micro"))
    assert (info["format"], info["frames"], info["width"], info["height"]) == ("euroc", 95, 752, 480)
    cam = info["camera"]
    assert cam["model"] == "radtan" and (cam["fx"], cam["fy"], cam["cx"], cam["cy"]) == (458.654, 457.296, 367.215, 248.375)
    assert cam["distortion"] == [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    gt = info["groundtruth"]
    assert gt["count"] == 74
    assert gt["span_s"] == pytest.approx(73 * 0.05, abs=1e-3)  # 74 frames at 20 Hz
    assert gt["path_length_m"] < 0.03  # standing still: mocap jitter only
    first_ns = int(data_path("euroc_V1_01_micro", "mav0", "cam0", "data.csv").read_text().splitlines()[1].split(",")[0])
    assert info["timestamps"]["first"] == pytest.approx(first_ns / 1e9, abs=1e-6)


def test_tartanair(capsys):
    info = _info_json(capsys, data_path("tartanair_hospital_P000"))
    assert (info["format"], info["frames"], info["width"], info["height"]) == ("tartanair", 189, 640, 480)
    assert info["camera"] == {"model": "none", "fx": 320.0, "fy": 320.0, "cx": 320.0, "cy": 240.0, "distortion": []}
    raw = np.loadtxt(data_path("tartanair_hospital_P000", "pose_left.txt"))
    gt = info["groundtruth"]
    assert gt["count"] == 189 and gt["span_s"] == pytest.approx(18.8)
    # the axis permutation leaves lengths alone: the raw NED positions give the same path
    assert gt["path_length_m"] == pytest.approx(np.linalg.norm(np.diff(raw[:, :3], axis=0), axis=1).sum(), rel=1e-9)
    assert gt["path_length_m"] == pytest.approx(14.6, abs=0.1)


def test_sequence_without_groundtruth_is_null(capsys, tmp_path):
    (tmp_path / "a.png").symlink_to(data_path("tartanair_hospital_P000", "image_left", "000000_left.png"))
    (tmp_path / "camera.yaml").write_text("fx: 320\nfy: 320\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n")
    info = _info_json(capsys, tmp_path, "--format", "folder")
    assert info["groundtruth"] is None and info["frames"] == 1


def test_text_output(capsys):
    assert main(["info", str(data_path("kitti_odometry"))]) == 0
    out = capsys.readouterr().out
    assert "frames            51" in out and "resolution        1226x370" in out
    assert "51 of 51 frames" in out and "fx=707.091" in out


@pytest.mark.parametrize("folder,message", [
    ("does_not_exist", "sequence folder not found"),
    ("trajectories", "unknown dataset layout"),
    ("hpatches_v_graffiti", "camera file not found"),  # images but no camera.yaml
])
def test_bad_input_exits_2_with_a_message(capsys, folder, message):
    path = data_path() / folder
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("momentba info: error:") and message in err and str(path) in err
