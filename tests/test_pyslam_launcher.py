"""adapters.pyslam.run without pyslam: the files it writes for pyslam's Config and readers, its
frame report and its argument checks (the runs themselves: tests/test_pyslam_real.py and
eval/pyslam_e2e.py under make test-pyslam)."""
import argparse

import numpy as np
import pytest
import yaml

from adapters.pyslam import run
from conftest import data_path
from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.io import load_sequence


def args_for(path, **kw):
    return argparse.Namespace(dataset=str(path), num_features=kw.get("num_features", 1500))


def test_kitti_config_stages_times_and_links_images(tmp_path):
    seq = load_sequence(data_path("kitti_odometry"))
    path = run.write_pyslam_config(seq, args_for(data_path("kitti_odometry")), tmp_path, 20, {"kNumMinPointsForNewKf": 20})
    config = yaml.safe_load(path.read_text())
    section = config[config["DATASET"]["type"]]
    assert section["type"] == "kitti" and section["sensor_type"] == "mono"
    staged = tmp_path / "dataset" / "sequences" / section["name"]
    assert (staged / "image_0" / "000000.png").is_file()
    np.testing.assert_allclose(np.loadtxt(staged / "times.txt"), seq.timestamps[:20], atol=1e-6)
    assert config["GLOBAL_PARAMETERS"] == {"kNumMinPointsForNewKf": 20, "kUseLoopClosing": False}
    assert config["SAVE_TRAJECTORY"]["save_trajectory"] is False
    settings = yaml.safe_load((tmp_path / "settings.yaml").read_text())  # pyslam reads it with yaml.load
    cam = seq.camera
    assert (settings["Camera.fx"], settings["Camera.cy"], settings["Camera.width"]) == (cam.fx, cam.cy, cam.width)
    assert settings["FeatureTrackerConfig.nFeatures"] == 1500 and settings["Viewer.on"] == 0


def test_tartanair_config_points_at_the_folder(tmp_path):
    root = data_path("tartanair_hospital_P000")
    seq = load_sequence(root)
    config = yaml.safe_load(run.write_pyslam_config(seq, args_for(root), tmp_path, len(seq), {}).read_text())
    section = config["TARTANAIR_DATASET"]
    assert (section["base_path"], section["name"]) == (str(root.parent), root.name)
    assert section["sensor_type"] == "mono"


def test_other_formats_are_refused(tmp_path):
    seq = argparse.Namespace(format="euroc")
    with pytest.raises(DatasetError, match="KITTI and TartanAir readers only"):
        run.pyslam_dataset(seq, tmp_path, tmp_path, 10)


def test_frames_report_lists_gaps_after_the_first_pose():
    rep = run.frames_report([3, 4, 6, 7], 9)
    assert rep == {"frames": 9, "frames_with_pose": 4, "first_pose_frame": 3, "missing_after_first": [5, 8]}
    assert run.frames_report([], 5)["first_pose_frame"] is None


@pytest.mark.parametrize("text, message", [
    ("GLOBAL_PARAMETERS:\n  kUseLoopClosing: True\n", "kUseLoopClosing: True is not supported"),
    ("DATASET: {}\n", "only GLOBAL_PARAMETERS / TRACKER_OPTIONS"),
    ("TRACKER_OPTIONS:\n  min_texture: [1]\n", "TRACKER_OPTIONS \\['min_texture'\\]"),
    ("GLOBAL_PARAMETERS: [1]\n", "must be mappings"),
])
def test_bad_config_files_are_named(tmp_path, text, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=message):
        run.read_run_config(bad)


def test_config_file_sections_are_returned(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("GLOBAL_PARAMETERS:\n  kNumMinPointsForNewKf: 20\nTRACKER_OPTIONS:\n  min_texture: 1.0e-5\n")
    assert run.read_run_config(good) == ({"kNumMinPointsForNewKf": 20}, {"min_texture": 1e-5})
    assert run.read_run_config(None) == ({}, {})


def test_shipped_weak_texture_config_builds_a_tracker():
    """adapters/pyslam/weak_texture.yaml: pyslam initializer Parameters and tracker options that the
    adapter's tracker factory accepts, with lower detector floors than the defaults."""
    from adapters.pyslam.config import MOMENTBA_NCC, build_tracker

    params, options = run.read_run_config(run.WEAK_TEXTURE_CONFIG)
    assert params["kInitializerNumMinTriangulatedPoints"] < 150 and "kUseLoopClosing" not in params
    tracker = build_tracker(**dict(MOMENTBA_NCC, **options))
    default = build_tracker(**MOMENTBA_NCC)
    assert tracker.similarity.options.min_texture < default.similarity.options.min_texture
    assert tracker.similarity.fill_texture < default.similarity.fill_texture


def test_arguments_are_checked():
    with pytest.raises(SystemExit):
        run.parse_args(["--dataset", "x", "--out", "y", "--frontend", "orb2", "--cov", "constant"])
    with pytest.raises(SystemExit):
        run.parse_args(["--dataset", "x", "--out", "y", "--num-features", "0"])
    a = run.parse_args(["--dataset", "x", "--out", "y", "--frontend", "learned", "--cov", "constant"])
    assert (a.frontend, a.cov, a.num_features) == ("learned", "constant", 2000)
