"""true_correspondences against closed forms (translation parallel / along the axis of a
fronto-parallel plane, pure rotation = homography K R K^-1) and visibility rules."""
import numpy as np
import pytest

from momentba_plugin.errors import GeometryError
from momentba_plugin.geometry.camera import PinholeCamera
from momentba_plugin.geometry.correspondence import true_correspondences
from momentba_plugin.geometry.lie import make_pose, so3_exp

CAM = PinholeCamera(300.0, 310.0, 159.5, 119.5, 320, 240)
Z = 4.0


def _plane_depth(z=Z):
    return np.full((CAM.height, CAM.width), z, np.float32)


def _pixels(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([rng.integers(20, CAM.width - 20, n), rng.integers(20, CAM.height - 20, n)], 1).astype(float)


def test_translation_parallel_to_plane_shifts_by_fx_t_over_z():
    uv = _pixels()
    tx, ty = 0.12, -0.05
    T_b = make_pose(np.eye(3), [tx, ty, 0.0])  # camera b moved right/up: the scene moves left/down
    uv_b, vis = true_correspondences(uv, _plane_depth(), np.eye(4), T_b, CAM)
    assert vis.all()
    np.testing.assert_allclose(uv_b[:, 0], uv[:, 0] - CAM.fx * tx / Z, atol=1e-9)
    np.testing.assert_allclose(uv_b[:, 1], uv[:, 1] - CAM.fy * ty / Z, atol=1e-9)


def test_forward_translation_scales_about_principal_point():
    uv = _pixels()
    tz = 1.0
    uv_b, vis = true_correspondences(uv, _plane_depth(), np.eye(4), make_pose(np.eye(3), [0, 0, tz]), CAM)
    scale = Z / (Z - tz)
    expect = np.stack([CAM.cx + (uv[:, 0] - CAM.cx) * scale, CAM.cy + (uv[:, 1] - CAM.cy) * scale], 1)
    inside = (expect[:, 0] >= -0.5) & (expect[:, 0] < CAM.width - 0.5) & (expect[:, 1] >= -0.5) & (expect[:, 1] < CAM.height - 0.5)
    np.testing.assert_allclose(uv_b, expect, atol=1e-9)
    np.testing.assert_array_equal(vis, inside)
    assert 0 < inside.sum() < len(uv)  # some points leave the image and are flagged


def test_pure_rotation_is_the_homography_K_R_Kinv_for_any_depth():
    uv = _pixels()
    R_wb = so3_exp(np.array([0.02, -0.05, 0.01]))
    depth = np.random.default_rng(1).uniform(1, 10, (CAM.height, CAM.width)).astype(np.float32)
    uv_b, vis = true_correspondences(uv, depth, np.eye(4), make_pose(R_wb, [0, 0, 0]), CAM)
    Hm = CAM.K @ R_wb.T @ np.linalg.inv(CAM.K)
    p = np.c_[uv, np.ones(len(uv))] @ Hm.T
    np.testing.assert_allclose(uv_b[vis], (p[:, :2] / p[:, 2:])[vis], atol=1e-8)
    assert vis.mean() > 0.9


def test_invalid_depth_and_behind_camera_are_not_visible():
    uv = np.array([[10.0, 10.0], [100.0, 50.0], [200.0, 100.0]])
    depth = _plane_depth()
    depth[10, 10] = 0.0
    depth[50, 100] = np.nan
    uv_b, vis = true_correspondences(uv, depth, np.eye(4), np.eye(4), CAM)
    np.testing.assert_array_equal(vis, [False, False, True])
    assert np.isnan(uv_b[:2]).all() and np.allclose(uv_b[2], uv[2])
    # camera b turned around: everything is behind it
    behind = make_pose(so3_exp(np.array([0.0, np.pi, 0.0])), [0, 0, 0])
    _, vis = true_correspondences(uv, _plane_depth(), np.eye(4), behind, CAM)
    assert not vis.any()


def test_occlusion_test_with_depth_b():
    uv = _pixels(50)
    T_b = make_pose(np.eye(3), [0.1, 0, 0])
    depth_b = _plane_depth()
    uv_b, vis = true_correspondences(uv, _plane_depth(), np.eye(4), T_b, CAM, depth_b=depth_b)
    assert vis.all()
    # an occluder at 2 m covers the left half of image b
    depth_b[:, : CAM.width // 2] = 2.0
    _, vis = true_correspondences(uv, _plane_depth(), np.eye(4), T_b, CAM, depth_b=depth_b)
    np.testing.assert_array_equal(vis, np.rint(uv_b[:, 0]) >= CAM.width // 2)


def test_nearest_depth_is_read_at_the_rounded_pixel():
    depth = _plane_depth()
    depth[:, 100:] = 8.0  # depth edge between columns 99 and 100
    uv = np.array([[99.4, 50.0], [99.6, 50.0]])
    T_b = make_pose(np.eye(3), [0.2, 0, 0])
    uv_b, _ = true_correspondences(uv, depth, np.eye(4), T_b, CAM)
    np.testing.assert_allclose(uv_b[:, 0], uv[:, 0] - CAM.fx * 0.2 / np.array([4.0, 8.0]), atol=1e-9)


def test_bad_inputs_raise_geometry_error():
    with pytest.raises(GeometryError, match="depth_a has shape"):
        true_correspondences(_pixels(3), np.ones((10, 10)), np.eye(4), np.eye(4), CAM)
    with pytest.raises(GeometryError, match=r"\(N, 2\)"):
        true_correspondences(np.zeros((3, 3)), _plane_depth(), np.eye(4), np.eye(4), CAM)
    distorted = PinholeCamera(300, 300, 160, 120, 320, 240, model="radtan", dist=(0.1, 0, 0, 0))
    with pytest.raises(GeometryError, match="undistorted"):
        true_correspondences(_pixels(3), _plane_depth(), np.eye(4), np.eye(4), distorted)
