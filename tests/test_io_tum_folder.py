"""TUM RGB-D and plain-folder loaders on layouts built here from shared TartanAir images."""
import cv2
import numpy as np
import pytest

from conftest import data_path
from momentba_plugin.errors import DatasetError
from momentba_plugin.geometry.lie import make_pose, so3_exp
from momentba_plugin.io import detect_format, load_sequence
from momentba_plugin.io.trajectory import write_tum

N = 6
T0 = 1305031102.0


def _tartan_image(i):
    return data_path("tartanair_hospital_P000", "image_left", f"{i:06d}_left.png")


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    return make_pose(so3_exp(rng.normal(size=(n, 3))), rng.normal(size=(n, 3)))


def _nearest(t_query, t_ref, max_diff):
    gaps = np.abs(t_query[:, None] - t_ref[None, :])
    j = gaps.argmin(axis=1)
    return j, gaps[np.arange(len(t_query)), j] <= max_diff


@pytest.fixture
def tum_root(tmp_path):
    """A freiburg1-named TUM folder: 6 frames at 30 Hz, gt at 100 Hz covering frames 2..5, depth for 0..4."""
    root = tmp_path / "rgbd_dataset_freiburg1_demo"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    t_rgb = T0 + np.arange(N) / 30.0
    rgb_lines, depth_lines = ["# color images"], ["# depth maps"]
    for i, t in enumerate(t_rgb):
        (root / "rgb" / f"{t:.6f}.png").symlink_to(_tartan_image(i))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        if i < N - 1:  # the last frame has no depth within 0.02 s
            td = t + 0.004
            mm = cv2.imread(str(data_path("tartanair_hospital_P000", "depth_left", f"{i:06d}_left_depth.png")),
                            cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), (mm.astype(np.uint32) * 5).astype(np.uint16))
            depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    t_gt = t_rgb[2] - 0.013 + np.arange(20) * 0.01
    write_tum(root / "groundtruth.txt", t_gt, _poses(20, 1))
    return root


def test_tum_layout_camera_and_association(tum_root):
    assert detect_format(tum_root) == "tum"
    seq = load_sequence(tum_root)
    assert seq.format == "tum" and len(seq) == N
    cam = seq.camera  # TUM's published fr1 calibration, chosen by the folder name
    assert cam.params == (517.3, 516.5, 318.6, 255.3) and cam.model == "radtan" and len(cam.dist) == 5
    t_gt = T0 + 2 / 30.0 - 0.013 + np.arange(20) * 0.01
    j, ok = _nearest(seq.timestamps, t_gt, 0.02)
    np.testing.assert_array_equal(seq.groundtruth_valid, ok)
    assert ok.tolist() == [False, False, True, True, True, True]
    np.testing.assert_allclose(seq.groundtruth[ok], _poses(20, 1)[j[ok]], atol=1e-12)


def test_tum_depth(tum_root):
    seq = load_sequence(tum_root)
    mm = cv2.imread(str(data_path("tartanair_hospital_P000", "depth_left", "000001_left_depth.png")),
                    cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(seq[1].depth, mm / 1000.0, rtol=1e-6)  # written as metres x 5000
    assert seq[N - 1].depth is None


def test_tum_camera_yaml_wins_and_unknown_camera_is_an_error(tum_root, tmp_path):
    (tum_root / "camera.yaml").write_text("fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n")
    assert load_sequence(tum_root).camera.params == (500.0, 500.0, 320.0, 240.0)
    (tum_root / "camera.yaml").unlink()
    renamed = tum_root.rename(tmp_path / "my_kinect_run")
    with pytest.raises(DatasetError, match=r"my_kinect_run/camera.yaml"):
        load_sequence(renamed)


def test_tum_gt_that_does_not_associate(tum_root):
    write_tum(tum_root / "groundtruth.txt", T0 + 100 + np.arange(5) * 0.01, _poses(5, 2))
    with pytest.raises(DatasetError, match=r"groundtruth.txt does not associate with any frame within 0.02 s"):
        load_sequence(tum_root)


def test_tum_missing_listed_image(tum_root):
    first = sorted((tum_root / "rgb").iterdir())[0]
    first.unlink()
    with pytest.raises(DatasetError, match=rf"file listed in .*rgb.txt not found: .*{first.name}"):
        load_sequence(tum_root)


CAMERA_YAML = "fx: 320\nfy: 320\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n"


@pytest.mark.parametrize("subfolder", ["", "images"])
def test_folder(tmp_path, subfolder):
    root = tmp_path / "clip"
    (root / subfolder).mkdir(parents=True, exist_ok=True)
    for i in range(4):
        (root / subfolder / f"frame_{i:03d}.png").symlink_to(_tartan_image(i))
    (root / "camera.yaml").write_text(CAMERA_YAML)
    assert detect_format(root) == "folder"
    seq = load_sequence(root)
    assert seq.format == "folder" and len(seq) == 4 and seq.groundtruth is None
    np.testing.assert_allclose(seq.timestamps, np.arange(4) / 10.0)
    assert seq[2].path.endswith("frame_002.png")
    np.testing.assert_array_equal(seq[2].image[..., ::-1], cv2.imread(str(_tartan_image(2))))  # RGB of BGR
    # times and ground truth
    times = np.array([5.0, 5.2, 5.4, 5.6])
    np.savetxt(root / "times.txt", times)
    write_tum(root / "groundtruth.txt", times[1:] + 0.005, _poses(3, 4))
    seq = load_sequence(root)
    np.testing.assert_allclose(seq.timestamps, times)
    assert seq.groundtruth_valid.tolist() == [False, True, True, True]
    np.testing.assert_allclose(seq.groundtruth[1:], _poses(3, 4), atol=1e-12)


def test_folder_needs_camera_yaml(tmp_path):
    (tmp_path / "a.png").symlink_to(_tartan_image(0))
    with pytest.raises(DatasetError, match=r"camera file not found: .*camera.yaml"):
        load_sequence(tmp_path)
