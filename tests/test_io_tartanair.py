"""TartanAir loader: NED -> OpenCV conversion checked photometrically with the clip's own depth."""
import cv2
import numpy as np
import pytest

from conftest import data_path
from momentba_plugin.errors import DatasetError
from momentba_plugin.geometry.lie import make_pose, se3_inverse, so3_exp
from momentba_plugin.io import detect_format, load_sequence
from momentba_plugin.io.tartanair import ned_to_cam
from momentba_plugin.io.trajectory import read_poses_tq

ROOT = ("tartanair_hospital_P000",)


@pytest.fixture(scope="module")
def tartan():
    return load_sequence(data_path(*ROOT), grey=True)


@pytest.fixture(scope="module")
def raw_ned_poses():
    return read_poses_tq(data_path(*ROOT, "pose_left.txt"))


def test_frames_camera_depth_and_times(tartan):
    assert detect_format(data_path(*ROOT)) == "tartanair" and len(tartan) == 189
    cam = tartan.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (320, 320, 320, 240, 640, 480)
    np.testing.assert_allclose(tartan.timestamps, np.arange(189) / 10.0)
    frame = tartan[5]
    assert frame.image.shape == (480, 640) and frame.image.dtype == np.uint8
    raw = cv2.imread(str(data_path(*ROOT, "depth_left", "000005_left_depth.png")), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert frame.depth.dtype == np.float32
    np.testing.assert_allclose(frame.depth, raw / 1000.0, rtol=1e-6)
    assert 0.1 < np.median(frame.depth[frame.depth > 0]) < 50  # indoor scene, metres (not mm)
    rgb = load_sequence(data_path(*ROOT))[5].image
    assert rgb.shape == (480, 640, 3)


def test_ned_to_cam_closed_form():
    # a NED body pose with identity rotation looks north: the converted camera is the identity
    np.testing.assert_allclose(ned_to_cam(np.eye(4)), np.eye(4))
    # yawed 90 deg (body x forward pointing east), 2 m north, 1 m up (z_ned = -1)
    T_ned = make_pose(so3_exp(np.array([0, 0, np.pi / 2])), np.array([2.0, 0.0, -1.0]))
    T_wc = ned_to_cam(T_ned)
    east, down, north = np.eye(3)  # the converted world's axes: x east, y down, z north
    np.testing.assert_allclose(T_wc[:3, 2], east, atol=1e-12)     # optical axis = body forward = east
    np.testing.assert_allclose(T_wc[:3, 1], down, atol=1e-12)     # image y = body z = down
    np.testing.assert_allclose(T_wc[:3, 3], 2 * north - down, atol=1e-12)
    assert np.linalg.det(T_wc[:3, :3]) == pytest.approx(1.0)


def _warp_next_into(seq, k, T_wk, T_wn):
    """Frame k+1 sampled at the projections of frame k's depth-backprojected pixels: (I_k, warped, valid)."""
    fk, fn = seq[k], seq[k + 1]
    K = seq.camera.K
    h, w = fk.depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    X = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) * fk.depth[..., None]
    T_nk = se3_inverse(T_wn) @ T_wk
    Y = X @ T_nk[:3, :3].T + T_nk[:3, 3]
    z = np.where(Y[..., 2] > 0.05, Y[..., 2], np.nan)
    mu, mv = K[0, 0] * Y[..., 0] / z + K[0, 2], K[1, 1] * Y[..., 1] / z + K[1, 2]
    valid = (fk.depth > 0) & np.isfinite(z) & (mu >= 0) & (mu <= w - 1) & (mv >= 0) & (mv <= h - 1)
    maps = [np.where(valid, m, -1).astype(np.float32) for m in (mu, mv)]
    warped = cv2.remap(fn.image.astype(np.float32), maps[0], maps[1], cv2.INTER_LINEAR)
    return fk.image.astype(np.float64), warped.astype(np.float64), valid


def _median_patch_ncc(seq, k, T_wk, T_wn, r=4):
    """Median NCC of 9x9 patches around frame k's corners between frame k and frame k+1 warped."""
    I_k, warped, valid = _warp_next_into(seq, k, T_wk, T_wn)
    pts = cv2.goodFeaturesToTrack(I_k.astype(np.uint8), 200, 0.01, 10).reshape(-1, 2).astype(int)
    h, w = I_k.shape
    pts = pts[(pts[:, 0] >= r) & (pts[:, 0] < w - r) & (pts[:, 1] >= r) & (pts[:, 1] < h - r)]
    off = np.arange(-r, r + 1)
    rows, cols = pts[:, 1, None, None] + off[:, None], pts[:, 0, None, None] + off[None, :]
    a, b = I_k[rows, cols].reshape(len(pts), -1), warped[rows, cols].reshape(len(pts), -1)
    inside = valid[rows, cols].reshape(len(pts), -1).all(axis=1)
    assert inside.sum() >= 50
    a = a[inside] - a[inside].mean(axis=1, keepdims=True)
    b = b[inside] - b[inside].mean(axis=1, keepdims=True)
    return float(np.median((a * b).sum(1) / np.sqrt((a * a).sum(1) * (b * b).sum(1) + 1e-12)))


FRAMES = (0, 47, 94, 141, 187)


@pytest.mark.parametrize("k", FRAMES)
def test_converted_poses_depth_and_intrinsics_agree(tartan, k):
    G = tartan.groundtruth
    assert _median_patch_ncc(tartan, k, G[k], G[k + 1]) > 0.7


@pytest.mark.parametrize("k", FRAMES)
def test_wrong_conventions_score_much_lower(tartan, raw_ned_poses, k):
    """The check can fail: NED poses used as if they were OpenCV, or the inverse permutation."""
    G, N = tartan.groundtruth, raw_ned_poses
    good = _median_patch_ncc(tartan, k, G[k], G[k + 1])
    P = ned_to_cam(np.eye(4))
    P[:3, :3] = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]]).T  # the inverse permutation
    wrong = [_median_patch_ncc(tartan, k, N[k], N[k + 1]),
             _median_patch_ncc(tartan, k, P @ N[k] @ P.T, P @ N[k + 1] @ P.T)]
    assert max(wrong) < 0.5 < good


def test_path_length(tartan, raw_ned_poses):
    p = tartan.groundtruth[:, :3, 3]
    length = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    assert length == pytest.approx(14.6, abs=0.1)  # "about 14.6 m" (data README)
    assert length == pytest.approx(np.linalg.norm(np.diff(raw_ned_poses[:, :3, 3], axis=0), axis=1).sum())


def _small_copy(tmp_path, n=3, depth="png"):
    """A TartanAir folder with the first n frames (images symlinked)."""
    src = data_path(*ROOT)
    root = tmp_path / "P000"
    (root / "image_left").mkdir(parents=True)
    (root / "depth_left").mkdir()
    for i in range(n):
        (root / "image_left" / f"{i:06d}_left.png").symlink_to(src / "image_left" / f"{i:06d}_left.png")
        png = src / "depth_left" / f"{i:06d}_left_depth.png"
        if depth == "png":
            (root / "depth_left" / png.name).symlink_to(png)
        else:
            metres = cv2.imread(str(png), cv2.IMREAD_UNCHANGED) / 1000.0 + 0.25
            np.save(root / "depth_left" / f"{i:06d}_left_depth.npy", metres.astype(np.float32))
    lines = (src / "pose_left.txt").read_text().splitlines()[:n]
    (root / "pose_left.txt").write_text("\n".join(lines) + "\n")
    return root


def test_npy_depth(tmp_path):
    root = _small_copy(tmp_path, depth="npy")
    frame = load_sequence(root)[1]
    np.testing.assert_allclose(frame.depth, np.load(root / "depth_left" / "000001_left_depth.npy"))


def test_camera_yaml_and_times_override(tmp_path):
    root = _small_copy(tmp_path)
    (root / "camera.yaml").write_text("fx: 300\nfy: 301\ncx: 319.5\ncy: 239.5\nwidth: 640\nheight: 480\n")
    np.savetxt(root / "times.txt", [10.0, 10.1, 10.25])
    seq = load_sequence(root)
    assert seq.camera.params == (300.0, 301.0, 319.5, 239.5)
    np.testing.assert_allclose(seq.timestamps, [10.0, 10.1, 10.25])
    (root / "camera.yaml").write_text("fx: 300\nfy: 301\ncx: 319.5\ncy: 239.5\nwidth: 320\nheight: 240\n")
    with pytest.raises(DatasetError, match="is 640x480 pixels but the camera says 320x240"):
        load_sequence(root)


def test_pose_count_must_match_images(tmp_path):
    root = _small_copy(tmp_path)
    lines = (root / "pose_left.txt").read_text().splitlines()
    (root / "pose_left.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(DatasetError, match="pose_left.txt has 2 poses but image_left/ has 3 images"):
        load_sequence(root)


def test_missing_depth_file(tmp_path):
    root = _small_copy(tmp_path)
    (root / "depth_left" / "000002_left_depth.png").unlink()
    with pytest.raises(DatasetError, match="depth map for 000002_left.png not found"):
        load_sequence(root)
