"""VO geometry: triangulation, two-view model fitting and the ORB-SLAM-style initialiser on exact
synthetic two-view scenes, and the distorted -> undistorted covariance mapping."""
import numpy as np
import pytest

from momentba_plugin.geometry.camera import PinholeCamera
from momentba_plugin.geometry.lie import rotation_angle, se3_exp, transform_points
from momentba_plugin.vo import triangulation as tri
from momentba_plugin.vo import twoview as tv
from momentba_plugin.vo.config import InitializerConfig
from momentba_plugin.vo.initializer import initialize_two_view
from momentba_plugin.vo.measurements import floored_information, to_undistorted

K = (500.0, 480.0, 320.0, 240.0)


def project(T_cw, X):
    Xc = transform_points(T_cw, X)
    return np.column_stack([K[0] * Xc[:, 0] / Xc[:, 2] + K[2], K[1] * Xc[:, 1] / Xc[:, 2] + K[3]])


def scene(rng, n=300, planar=False):
    x, y = rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n)
    z = np.full(n, 4.0) if planar else rng.uniform(2.5, 8.0, n)
    return np.column_stack([x, y, z])


def two_views(rng, motion, planar=False, sigma=0.5, n=300):
    X = scene(rng, n, planar)
    T2 = se3_exp(np.asarray(motion, float))
    x1 = project(np.eye(4), X) + rng.normal(0, sigma, (n, 2))
    x2 = project(T2, X) + rng.normal(0, sigma, (n, 2))
    info = np.broadcast_to(np.eye(2) / sigma**2, (n, 2, 2)).copy()
    return x1, x2, info, T2, X


# ------------------------------------------------------------------------------------ triangulation
def test_triangulation_exact_two_views_and_per_point_poses():
    rng = np.random.default_rng(0)
    X = scene(rng, 50)
    T1 = se3_exp(np.array([0.1, -0.2, 0.05, 0.02, -0.03, 0.01]))
    T2 = se3_exp(np.array([0.6, 0.1, -0.1, -0.05, 0.08, 0.02]))
    got = tri.triangulate(T1, T2, project(T1, X), project(T2, X), K)
    np.testing.assert_allclose(got, X, atol=1e-8)
    # one pose per point gives the same answer
    got_pp = tri.triangulate(np.repeat(T1[None], 50, 0), np.repeat(T2[None], 50, 0), project(T1, X), project(T2, X), K)
    np.testing.assert_allclose(got_pp, X, atol=1e-8)


def test_parallax_and_checks_closed_form():
    # two centres 1 m apart, a point 1 m in front of their midpoint: the rays meet at 2*atan(0.5)
    X = np.array([[0.5, 0.0, 1.0]])
    cos = tri.parallax_cos(np.zeros(3), np.array([1.0, 0, 0]), X)
    assert np.degrees(np.arccos(cos[0])) == pytest.approx(np.degrees(2 * np.arctan(0.5)), abs=1e-9)
    T2 = se3_exp(np.array([-1.0, 0, 0, 0, 0, 0]))  # camera 2 centre at x = +1
    info = np.eye(2)[None]
    ok, par = tri.check_points(np.eye(4), T2, X, project(np.eye(4), X), project(T2, X), info, info, K,
                               chi2_max=5.991, min_parallax_deg=1.0)
    assert ok.all() and par.all()
    # a point behind the cameras fails cheirality; a 3 px error with unit information fails chi^2 5.991
    ok, _ = tri.check_points(np.eye(4), T2, -X, project(np.eye(4), X), project(T2, X), info, info, K,
                             chi2_max=5.991, min_parallax_deg=1.0)
    assert not ok.any()
    ok, _ = tri.check_points(np.eye(4), T2, X, project(np.eye(4), X) + [3.0, 0.0], project(T2, X), info, info, K,
                             chi2_max=5.991, min_parallax_deg=1.0)
    assert not ok.any()


# ------------------------------------------------------------------------------------ model fitting
def test_minimal_hypotheses_are_exact_without_noise():
    rng = np.random.default_rng(1)
    T2 = se3_exp(np.array([0.4, 0.05, 0.1, 0.02, 0.05, -0.01]))
    X = scene(rng, 40)
    x1, x2 = project(np.eye(4), X), project(T2, X)
    F = tv.fundamental_hypotheses(x1, x2, np.arange(8)[None])[0]
    h1, h2 = np.column_stack([x1, np.ones(40)]), np.column_stack([x2, np.ones(40)])
    algebraic = np.abs(np.einsum("ni,ij,nj->n", h2, F / np.linalg.norm(F), h1))
    assert algebraic.max() < 1e-9
    Xp = scene(rng, 40, planar=True)
    H = tv.homography_hypotheses(project(np.eye(4), Xp), project(T2, Xp), np.arange(4)[None])[0]
    p = np.einsum("ij,nj->ni", H, np.column_stack([project(np.eye(4), Xp), np.ones(40)]))
    np.testing.assert_allclose(p[:, :2] / p[:, 2:], project(T2, Xp), atol=1e-6)


def test_mahalanobis_transfer_error_uses_the_covariance_direction():
    # a 2 px error along x: chi^2 = 4 / sigma_x^2 for an anisotropic covariance with sigma_x^2 = 4
    H = np.eye(3)[None]
    x1 = np.array([[100.0, 100.0]])
    x2 = x1 + [2.0, 0.0]
    info_aniso = np.linalg.inv(np.diag([4.0, 0.25]))[None]
    info_rot = np.linalg.inv(np.diag([0.25, 4.0]))[None]
    a, _ = tv.homography_chi2(H, x1, x2, info_aniso, info_aniso)
    b, _ = tv.homography_chi2(H, x1, x2, info_rot, info_rot)
    assert a[0, 0] == pytest.approx(1.0) and b[0, 0] == pytest.approx(16.0)


# ------------------------------------------------------------------------------------ initialiser
MOTION = [0.35, 0.05, 0.03, 0.01, 0.03, 0.0]


def test_general_scene_chooses_the_fundamental_model_and_recovers_the_motion():
    rng = np.random.default_rng(2)
    x1, x2, info, T2, X = two_views(rng, MOTION)
    r = initialize_two_view(x1, x2, info, info, K)
    assert r.ok, r.reason
    assert r.model == "essential" and r.ratio_h < 0.45
    assert np.degrees(rotation_angle(r.T_cw_2[:3, :3].T @ T2[:3, :3])) < 0.3
    t, t_true = r.T_cw_2[:3, 3], T2[:3, 3]
    assert np.degrees(np.arccos(t @ t_true / np.linalg.norm(t) / np.linalg.norm(t_true))) < 3.0
    assert np.median(r.points[r.good, 2]) == pytest.approx(1.0)  # scale: median depth 1
    assert r.good.sum() > 0.8 * len(x1)


def test_planar_scene_chooses_the_homography():
    rng = np.random.default_rng(3)
    x1, x2, info, T2, _ = two_views(rng, MOTION, planar=True)
    r = initialize_two_view(x1, x2, info, info, K)
    assert r.ok, r.reason
    assert r.model == "homography"
    assert np.degrees(rotation_angle(r.T_cw_2[:3, :3].T @ T2[:3, :3])) < 0.5


def test_planar_scene_with_conservative_covariance_selects_h_by_ratio():
    # with covariances larger than the true noise (as ORB-SLAM's 1 px), R_H itself exceeds 0.45
    rng = np.random.default_rng(4)
    x1, x2, _, _, _ = two_views(rng, MOTION, planar=True, sigma=0.2)
    info = np.broadcast_to(np.eye(2), (len(x1), 2, 2)).copy()
    r = initialize_two_view(x1, x2, info, info, K)
    assert r.ratio_h > 0.45 and r.model == "homography" and r.ok


@pytest.mark.parametrize("motion", [[0, 0, 0, 0, 0, 0], [0, 0, 0, 0.01, 0.03, 0.0]], ids=["static", "rotation"])
def test_no_parallax_is_refused(motion):
    rng = np.random.default_rng(5)
    for planar in (False, True):
        x1, x2, info, _, _ = two_views(rng, motion, planar=planar)
        r = initialize_two_view(x1, x2, info, info, K)
        assert not r.ok and r.reason


def orb_like_still_matches(rng, n=400, mismatch=0.12):
    """A still camera seen through ORB: each corner re-detected on its pyramid level's grid
    (1.2^octave px), sigma^2 = 1.2^(2 octave) px^2 (+1 px^2 floor), and a share of gross mismatches."""
    x = project(np.eye(4), scene(rng, n))
    grid = 1.2 ** rng.integers(0, 8, n)
    x1 = np.round(x / grid[:, None]) * grid[:, None]
    x2 = np.round((x + rng.normal(0, 0.3, (n, 2))) / grid[:, None]) * grid[:, None]
    bad = rng.random(n) < mismatch
    x2[bad] += rng.uniform(-60, 60, (bad.sum(), 2))
    info = floored_information((grid**2)[:, None, None] * np.eye(2), 1.0)
    return x1, x2, info


def test_still_camera_with_orb_like_noise_and_mismatches_is_refused():
    for seed in range(10):
        x1, x2, info = orb_like_still_matches(np.random.default_rng(100 + seed))
        r = initialize_two_view(x1, x2, info, info, K)
        assert not r.ok and r.reason


def test_fit_rotation_recovers_a_pure_rotation_despite_mismatches():
    rng = np.random.default_rng(7)
    X = scene(rng, 200)
    T2 = se3_exp(np.array([0, 0, 0, 0.02, -0.03, 0.01]))
    x1, x2 = project(np.eye(4), X), project(T2, X) + rng.normal(0, 0.3, (200, 2))
    x2[:30] += rng.uniform(20, 60, (30, 2)) * rng.choice([-1, 1], (30, 2))
    info = np.broadcast_to(np.eye(2) / 0.3**2, (200, 2, 2)).copy()
    R, explained = tv.fit_rotation(x1, x2, info, K, 5.991)
    assert np.degrees(rotation_angle(R.T @ T2[:3, :3])) < 0.05  # 0.3 px at f = 500 px is 0.034 deg per point
    assert not explained[:30].any() and explained[30:].mean() > 0.9


def test_fit_rotation_does_not_explain_translation_parallax():
    # the general scene moved by MOTION (0.35 m sideways at 2.5-8 m depth): no rotation explains it
    x1, x2, info, _, _ = two_views(np.random.default_rng(8), MOTION)
    _, explained = tv.fit_rotation(x1, x2, info, K, 5.991)
    assert explained.mean() < 0.2


def test_rotation_chi2_is_zero_for_the_infinite_homography_transfer():
    rng = np.random.default_rng(9)
    X = scene(rng, 50)
    T2 = se3_exp(np.array([0, 0, 0, 0.05, 0.02, -0.04]))
    info = np.broadcast_to(np.eye(2), (50, 2, 2)).copy()
    assert np.allclose(tv.rotation_chi2(T2[None, :3, :3], project(np.eye(4), X), project(T2, X), info, K), 0, atol=1e-12)


def test_too_few_matches_refused():
    rng = np.random.default_rng(6)
    x1, x2, info, _, _ = two_views(rng, MOTION, n=40)
    r = initialize_two_view(x1, x2, info, info, K, InitializerConfig(min_matches=80))
    assert not r.ok and "matches" in r.reason


# ------------------------------------------------------------------------------------ measurements
def test_covariance_mapped_with_the_undistortion_jacobian():
    cam = PinholeCamera(458.654, 457.296, 367.215, 248.375, 752, 480, "radtan",
                        (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
    uv_d = np.array([[50.0, 40.0], [700.0, 450.0], [367.0, 248.0]])
    cov_d = np.array([[[2.0, 0.5], [0.5, 0.3]]] * 3)
    uv, cov, info, ok = to_undistorted(cam, uv_d, cov_d)
    assert ok.all()
    # finite-difference Jacobian of undistortion, independent of the camera's analytic one
    eps = 1e-4
    J = np.zeros((3, 2, 2))
    for k in range(2):
        d = np.zeros(2)
        d[k] = eps
        J[:, :, k] = (cam.undistort_points(uv_d + d) - cam.undistort_points(uv_d - d)) / (2 * eps)
    np.testing.assert_allclose(cov, J @ cov_d @ J.transpose(0, 2, 1), rtol=1e-5)
    np.testing.assert_allclose(info @ cov, np.broadcast_to(np.eye(2), (3, 2, 2)), atol=1e-9)
    # the corner is stretched by the undistortion: its covariance grows
    assert np.trace(cov[0]) > np.trace(cov_d[0])


def test_unusable_covariances_are_flagged():
    cam = PinholeCamera(300, 300, 320, 240, 640, 480)
    cov = np.array([np.eye(2), np.zeros((2, 2)), np.full((2, 2), np.nan)])
    _, out, info, ok = to_undistorted(cam, np.array([[10.0, 10], [20, 20], [30, 30]]), cov)
    assert ok.tolist() == [True, False, False]
    assert np.isfinite(info).all()


def test_floored_information_is_the_inverse_of_the_widened_covariance():
    # a sub-pixel anisotropic covariance (eigenvalues 0.01 and 0.5 px², rotated 30 deg) plus 1 px² I
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    R = np.array([[c, -s], [s, c]])
    cov = (R @ np.diag([0.01, 0.5]) @ R.T)[None]
    info = floored_information(cov, 1.0)
    # eigenvalues of the widened covariance are 1.01 and 1.5, with the same eigenvectors
    np.testing.assert_allclose(info[0], R @ np.diag([1 / 1.01, 1 / 1.5]) @ R.T, rtol=1e-12)
    np.testing.assert_allclose(floored_information(cov, 0.0)[0], np.linalg.inv(cov[0]), rtol=1e-9)
    # a 0.5 px error along the tight axis: chi^2 25 with the tracker's covariance, passes with the floor
    e = R @ np.array([0.5, 0.0])
    assert e @ np.linalg.inv(cov[0]) @ e > 5.991 > e @ info[0] @ e
