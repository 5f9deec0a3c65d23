"""PinholeCamera: OpenCV as the independent reference for projection and undistortion; closed-form
checks for the rest; config validation."""
import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from momentba_plugin.errors import ConfigError, GeometryError
from momentba_plugin.geometry import PinholeCamera

SETTINGS = settings(max_examples=40, deadline=None)

EUROC = PinholeCamera(458.654, 457.296, 367.215, 248.375, 752, 480, "radtan",
                      (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
RADTAN_K3 = PinholeCamera(500.0, 505.0, 320.5, 240.5, 640, 480, "radtan", (-0.35, 0.2, 0.001, -0.0005, -0.06))
# strong fisheye: 640x480 with ~160 deg diagonal field of view, large coefficients
STRONG_FISHEYE = PinholeCamera(380.0, 380.0, 319.5, 239.5, 640, 480, "equidistant", (-0.2, 0.1, -0.05, 0.01))
# TUM-VI's 195 deg fisheye: the image corners look beyond 90 deg, where no pinhole pixel exists
TUMVI = PinholeCamera(190.97, 190.97, 254.93, 256.90, 512, 512, "equidistant",
                      (0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182))
DISTORTED = [EUROC, RADTAN_K3, STRONG_FISHEYE]

#: OpenCV iterations run to convergence (its default stops after 5 (radtan) / 10 (fisheye) steps)
CV_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-14)


def image_grid(cam, n=120):
    """A dense grid over the whole image, corners and edges included (distorted pixels)."""
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, n), np.linspace(0, cam.height - 1, n))
    return np.stack([u.ravel(), v.ravel()], 1)


def cv_project(cam, P):
    D = np.array(cam.dist)
    if cam.model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(P[:, None, :], np.zeros(3), np.zeros(3), cam.K, D)
    else:
        uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, D)
    return uv.reshape(-1, 2)


def cv_undistort(cam, uv, criteria=CV_CRITERIA):
    D = np.array(cam.dist)
    fn = cv2.fisheye.undistortPoints if cam.model == "equidistant" else cv2.undistortPoints
    return fn(uv[:, None, :], cam.K, D, P=cam.K, criteria=criteria).reshape(-1, 2)


def points_in_view(rng, n, half_fov=1.0):
    """Camera-frame points at 0.5-20 m whose ray makes at most `half_fov` rad with the optical axis."""
    theta = rng.uniform(0, half_fov, n)
    az = rng.uniform(0, 2 * np.pi, n)
    d = rng.uniform(0.5, 20, n)
    return d[:, None] * np.stack([np.sin(theta) * np.cos(az), np.sin(theta) * np.sin(az), np.cos(theta)], 1)


# ---------------------------------------------------------------------------------- projection
@SETTINGS
@given(f=st.floats(100, 1000), c=st.floats(100, 500), k=st.lists(st.floats(-0.5, 0.5), min_size=5, max_size=5),
       p=st.lists(st.floats(-0.01, 0.01), min_size=2, max_size=2), seed=st.integers(0, 2**31))
def test_radtan_projection_matches_opencv(f, c, k, p, seed):
    cam = PinholeCamera(f, 1.02 * f, c, 0.8 * c, 1000, 800, "radtan", (k[0], k[1], p[0], p[1], k[2]))
    P = points_in_view(np.random.default_rng(seed), 200, half_fov=0.8)
    uv, valid = cam.project(P)
    assert valid.all()
    np.testing.assert_allclose(uv, cv_project(cam, P), atol=1e-8 * f, rtol=0)


@SETTINGS
@given(f=st.floats(100, 800), k=st.lists(st.floats(-0.3, 0.3), min_size=4, max_size=4), seed=st.integers(0, 2**31))
def test_equidistant_projection_matches_opencv(f, k, seed):
    cam = PinholeCamera(f, f * 0.98, 320.0, 240.0, 640, 480, "equidistant", k)
    P = points_in_view(np.random.default_rng(seed), 200, half_fov=1.5)
    uv, valid = cam.project(P)
    assert valid.all()
    np.testing.assert_allclose(uv, cv_project(cam, P), atol=1e-8 * f, rtol=0)


def test_project_undistorted_is_k_over_z_and_masks_points_behind():
    P = np.array([[0.1, -0.2, 2.0], [1.0, 1.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1e-9]])
    uv, valid = EUROC.project_undistorted(P)
    np.testing.assert_array_equal(valid, [True, False, False, False])
    np.testing.assert_allclose(uv[0], [EUROC.fx * 0.05 + EUROC.cx, EUROC.fy * -0.1 + EUROC.cy])
    uv_d, valid_d = EUROC.project(P)
    np.testing.assert_array_equal(valid_d, valid)
    assert np.isfinite(uv_d).all() and np.isfinite(uv).all()
    np.testing.assert_allclose(uv_d[:1], EUROC.distort_points(uv[:1]))


# -------------------------------------------------------------------------------- undistortion
@pytest.mark.parametrize("cam", DISTORTED, ids=["euroc", "radtan_k3", "strong_fisheye"])
def test_undistort_round_trip_over_whole_image(cam):
    uv = image_grid(cam)
    und = cam.undistort_points(uv)  # raises if any point of the image does not converge
    np.testing.assert_allclose(cam.distort_points(und), uv, atol=1e-6, rtol=0)
    assert np.abs(cam.distort_points(und) - uv).max() < 1e-8  # what it actually reaches


@pytest.mark.parametrize("cam", DISTORTED, ids=["euroc", "radtan_k3", "strong_fisheye"])
def test_undistort_matches_opencv(cam):
    # OpenCV iterated to convergence: both solve distort(x) = u, ours to < 1e-9 px. The solutions
    # agree to the conditioning of the inverse times that residual, so the tolerance is scaled by
    # the local magnification |J| (about 1-4 px/px here); OpenCV's fisheye criterion is on theta.
    uv = image_grid(cam)
    ours = cam.undistort_points(uv)
    gain = np.linalg.norm(cam.undistortion_jacobian(uv), ord=2, axis=(1, 2))
    err = np.abs(ours - cv_undistort(cam, uv)).max(axis=1)
    assert np.all(err <= 1e-8 * (1 + gain)), err.max()


def test_opencv_default_radtan_undistort_is_less_exact():
    # documents why the comparison above raises OpenCV's iteration count: its default 5 fixed-point
    # steps leave a visible error at EuRoC's corners, while our round trip is exact
    uv = image_grid(EUROC)
    default = cv_undistort(EUROC, uv, criteria=(cv2.TERM_CRITERIA_COUNT, 5, 0.0))
    assert np.abs(EUROC.distort_points(default) - uv).max() > 1e-3
    assert np.abs(EUROC.distort_points(EUROC.undistort_points(uv)) - uv).max() < 1e-8


@SETTINGS
@given(k=st.lists(st.floats(-0.05, 0.05), min_size=5, max_size=5), p=st.lists(st.floats(-0.005, 0.005), min_size=2, max_size=2),
       seed=st.integers(0, 2**31))
def test_random_radtan_distort_then_undistort(k, p, seed):
    # |k| <= 0.05 keeps the map invertible up to r = 1 (d r_d/d r >= 1 - 15 * 0.05 - 6 * 0.005 > 0);
    # beyond a fold the preimage on the principal point's branch is returned instead (next test)
    cam = PinholeCamera(400.0, 400.0, 320.0, 240.0, 640, 480, "radtan", (k[0], k[1], p[0], p[1], k[2]))
    uv_u = np.random.default_rng(seed).uniform([0, 0], [639, 479], (300, 2))
    np.testing.assert_allclose(cam.undistort_points(cam.distort_points(uv_u)), uv_u, atol=1e-6, rtol=0)


def test_fisheye_beyond_90_degrees_is_reported_not_returned():
    uv = image_grid(TUMVI)
    with pytest.raises(GeometryError, match="did not converge"):
        TUMVI.undistort_points(uv)
    und, ok = TUMVI.undistort_points(uv, return_mask=True)
    # closed form of the boundary: the distorted radius theta_d reaches theta_d(pi/2) at 90 deg
    k1, k2, k3, k4 = TUMVI.dist
    t = np.pi / 2
    theta_d_max = t * (1 + k1 * t**2 + k2 * t**4 + k3 * t**6 + k4 * t**8)
    theta_d = np.linalg.norm((uv - [TUMVI.cx, TUMVI.cy]) / [TUMVI.fx, TUMVI.fy], axis=1)
    clear = np.abs(theta_d - theta_d_max) > 1e-3
    np.testing.assert_array_equal(ok[clear], theta_d[clear] < theta_d_max)
    assert 0.5 < ok.mean() < 1.0
    np.testing.assert_allclose(TUMVI.distort_points(und[ok]), uv[ok], atol=1e-6, rtol=0)


def test_points_beyond_a_fold_undistort_to_the_central_branch():
    # k2 = k3 = -0.09375 folds the radial map at r = 0.977: a point at r = 0.979 (beyond it) distorts
    # to a radius that r = 0.9755 also reaches; undistortion returns the latter, where det J > 0
    cam = PinholeCamera(400.0, 400.0, 320.0, 240.0, 640, 480, "radtan", (0.0, -0.09375, 0.0, 0.0, -0.09375))
    uv_u = np.array([[320.0 + 400.0 * 0.979, 240.0]])
    assert np.linalg.det(cam.distortion_jacobian(uv_u)) < 0
    back = cam.undistort_points(cam.distort_points(uv_u))
    assert np.linalg.det(cam.distortion_jacobian(back)) > 0
    r = (back[0, 0] - 320.0) / 400.0
    assert r < 0.977 and r * (1 - 0.09375 * r**4 - 0.09375 * r**6) == pytest.approx(
        0.979 * (1 - 0.09375 * 0.979**4 - 0.09375 * 0.979**6), abs=1e-12)


def test_radtan_fold_is_reported():
    # k1 = -0.9: the radial map r (1 - 0.9 r²) peaks at r = 0.608, r_d = 0.405; beyond, no inverse
    cam = PinholeCamera(400.0, 400.0, 320.0, 240.0, 640, 480, "radtan", (-0.9, 0.0, 0.0, 0.0))
    r_d = np.array([0.1, 0.3, 0.39, 0.42, 0.6])
    uv = np.c_[320.0 + 400.0 * r_d, np.full(5, 240.0)]
    _, ok = cam.undistort_points(uv, return_mask=True)
    np.testing.assert_array_equal(ok, [True, True, True, False, False])
    with pytest.raises(GeometryError, match="2 of 5"):
        cam.unproject(uv)


# ---------------------------------------------------------------------------------- Jacobians
@pytest.mark.parametrize("cam", DISTORTED + [TUMVI], ids=["euroc", "radtan_k3", "strong_fisheye", "tumvi"])
def test_undistortion_jacobian_matches_finite_differences(cam):
    uv, ok = image_grid(cam, 25), None
    _, ok = cam.undistort_points(uv, return_mask=True)
    uv = uv[ok]
    # stay clear of TUM-VI's 90 deg boundary, where the map is singular
    uv = uv[np.linalg.norm(cam.undistortion_jacobian(uv), axis=(1, 2)) < 50]
    h = 1e-3
    fd = np.stack([(cam.undistort_points(uv + h * e) - cam.undistort_points(uv - h * e)) / (2 * h) for e in np.eye(2)], -1)
    J = cam.undistortion_jacobian(uv)
    np.testing.assert_allclose(J, fd, atol=1e-6 * (1 + np.abs(J).max()), rtol=0)
    # and it is the inverse of the forward distortion Jacobian at the undistorted point
    np.testing.assert_allclose(J @ cam.distortion_jacobian(cam.undistort_points(uv)), np.broadcast_to(np.eye(2), J.shape),
                               atol=1e-10)


@pytest.mark.parametrize("cam", DISTORTED, ids=["euroc", "radtan_k3", "strong_fisheye"])
def test_distortion_jacobian_matches_finite_differences_including_centre(cam):
    uv_u = np.r_[[[cam.cx, cam.cy], [cam.cx + 1e-7, cam.cy]], cam.undistort_points(image_grid(cam, 15))]
    h = 1e-3
    fd = np.stack([(cam.distort_points(uv_u + h * e) - cam.distort_points(uv_u - h * e)) / (2 * h) for e in np.eye(2)], -1)
    np.testing.assert_allclose(cam.distortion_jacobian(uv_u), fd, atol=1e-6, rtol=1e-7)


def test_covariance_carried_by_jacobian_matches_monte_carlo():
    # Sigma_u = J Sigma_d J^T: sample distorted-pixel noise at a corner, undistort every sample
    rng = np.random.default_rng(4)
    uv = np.array([[20.0, 15.0]])
    Sigma_d = np.array([[2.0, 0.8], [0.8, 1.0]])
    samples = uv + rng.multivariate_normal([0, 0], Sigma_d, 200000) * 0.05
    und = EUROC.undistort_points(samples)
    J = EUROC.undistortion_jacobian(uv)[0]
    np.testing.assert_allclose(np.cov(und.T) / 0.05**2, J @ Sigma_d @ J.T, rtol=0.02)


# ------------------------------------------------------------------------- unproject & friends
@pytest.mark.parametrize("cam", DISTORTED + [EUROC.undistorted()], ids=["euroc", "radtan_k3", "strong_fisheye", "pinhole"])
def test_unproject_inverts_project(cam):
    uv = image_grid(cam, 30)
    rays = cam.unproject(uv)
    np.testing.assert_array_equal(rays[:, 2], 1.0)
    depth = np.linspace(0.5, 30, len(uv))
    P = cam.unproject(uv, depth)
    np.testing.assert_allclose(P[:, 2], depth)
    np.testing.assert_allclose(cam.project(P)[0], uv, atol=1e-8, rtol=0)
    np.testing.assert_allclose(cam.unproject(uv, 2.0), 2.0 * rays)
    with pytest.raises(GeometryError, match="depth"):
        cam.unproject(uv, depth[:-1])


def test_undistorted_and_scaled():
    pin = EUROC.undistorted()
    assert not pin.is_distorted and EUROC.is_distorted
    np.testing.assert_array_equal(pin.K, EUROC.K)
    uv = image_grid(pin, 10)
    np.testing.assert_array_equal(pin.undistort_points(uv), uv)
    half = EUROC.scaled(0.5)
    assert (half.width, half.height) == (376, 240)
    assert PinholeCamera(100, 100, 50, 50, 753, 481).scaled(0.5).width == 377  # as cv2.pyrDown
    # a pixel centre at u maps to (u + 0.5) s - 0.5 in the half-size image, with or without distortion
    P = points_in_view(np.random.default_rng(5), 50, 0.6)
    np.testing.assert_allclose(half.project(P)[0], (EUROC.project(P)[0] + 0.5) * 0.5 - 0.5, atol=1e-10)
    with pytest.raises(ConfigError, match="'s'"):
        EUROC.scaled(0.0)


def test_in_image():
    uv = np.array([[0.0, 0.0], [751.0, 479.0], [751.01, 10.0], [-0.01, 10.0], [5.0, 5.0], [np.nan, 3.0]])
    np.testing.assert_array_equal(EUROC.in_image(uv), [True, True, False, False, True, False])
    np.testing.assert_array_equal(EUROC.in_image(uv, border=5), [False, False, False, False, True, False])


def test_properties():
    np.testing.assert_array_equal(EUROC.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    assert EUROC.K.dtype == np.float64
    assert EUROC.params == (458.654, 457.296, 367.215, 248.375)
    assert not PinholeCamera(1, 1, 0, 0, 2, 2, "radtan", (0, 0, 0, 0)).is_distorted


# ------------------------------------------------------------------------------------ config I/O
@pytest.mark.parametrize("cam", DISTORTED + [TUMVI, EUROC.undistorted()])
def test_dict_and_yaml_round_trip(cam, tmp_path):
    assert PinholeCamera.from_dict(cam.to_dict()) == cam
    path = tmp_path / "camera.yaml"
    cam.to_yaml(path)
    back = PinholeCamera.from_yaml(path)
    assert back == cam
    np.testing.assert_array_equal(back.K, cam.K)
    assert back.dist == cam.dist


def test_synthetic_camera_yaml_format(tmp_path):
    path = tmp_path / "camera.yaml"
    path.write_text("fx: 320.0\nfy: 320.0\ncx: 319.5\ncy: 239.5\nwidth: 640\nheight: 480\n")
    cam = PinholeCamera.from_yaml(path)
    assert cam.model == "none" and cam.params == (320.0, 320.0, 319.5, 239.5) and (cam.width, cam.height) == (640, 480)
    assert yaml.safe_load(path.read_text()) == cam.to_dict()


GOOD = {"fx": 400.0, "fy": 400.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}


@pytest.mark.parametrize("change, field", [
    ({"fx": None}, "fx"),                     # None = delete the key
    ({"height": None}, "height"),
    ({"fov": 90}, "fov"),
    ({"fx": -1.0}, "fx"),
    ({"fy": 0}, "fy"),
    ({"cx": "abc"}, "cx"),
    ({"cy": float("nan")}, "cy"),
    ({"fx": True}, "fx"),
    ({"width": 640.5}, "width"),
    ({"width": 0}, "width"),
    ({"distortion_model": "fisheye", "distortion": [0, 0, 0, 0]}, "distortion_model"),
    ({"distortion_model": "radtan", "distortion": [0.1, 0.2, 0.0]}, "distortion"),
    ({"distortion_model": "equidistant", "distortion": [0.1, 0.2, 0.0, 0.0, 0.0]}, "distortion"),
    ({"distortion_model": "radtan"}, "distortion"),
    ({"distortion": [0.1, 0.0, 0.0, 0.0]}, "distortion_model"),
    ({"distortion_model": "radtan", "distortion": [0.1, "x", 0.0, 0.0]}, r"distortion\[1\]"),
    ({"distortion_model": "radtan", "distortion": 0.1}, "distortion"),
])
def test_bad_dicts_raise_config_error_naming_source_and_field(change, field):
    d = {**GOOD, **change}
    d = {k: v for k, v in d.items() if v is not None}
    with pytest.raises(ConfigError, match=rf"my/camera\.yaml.*{field}"):
        PinholeCamera.from_dict(d, source="my/camera.yaml")


def test_bad_files_raise_config_error_naming_the_file(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match="nope.yaml"):
        PinholeCamera.from_yaml(missing)
    broken = tmp_path / "broken.yaml"
    broken.write_text("fx: [1, 2\n")
    with pytest.raises(ConfigError, match="broken.yaml.*YAML"):
        PinholeCamera.from_yaml(broken)
    listy = tmp_path / "list.yaml"
    listy.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="list.yaml.*mapping"):
        PinholeCamera.from_yaml(listy)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**GOOD, "fx": -3}))
    with pytest.raises(ConfigError, match="bad.yaml.*'fx'"):
        PinholeCamera.from_yaml(bad)


def test_bad_point_arrays_raise_geometry_error():
    with pytest.raises(GeometryError, match=r"project\(P_c\).*\(N, 3\)"):
        EUROC.project(np.zeros((4, 2)))
    with pytest.raises(GeometryError, match="not finite"):
        EUROC.undistort_points(np.array([[1.0, np.nan]]))
    with pytest.raises(GeometryError, match="in_image"):
        EUROC.in_image(np.zeros(3))
