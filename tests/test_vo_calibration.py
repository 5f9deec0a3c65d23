"""Covariance calibration in the VO (`measurements.calibrated_covariance`, `fit_calibration`,
`FrontendConfig.calibration`): closed-form cases, recovery of known exponents from sampled errors,
config errors, and where the VO applies it."""
import numpy as np
import pytest

from momentba_plugin.errors import ConfigError, SolverError
from momentba_plugin.vo.config import CALIBRATION, config_from_dict
from momentba_plugin.vo.measurements import calibrated_covariance, fit_calibration


def _rot(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def test_identity_parameters_return_the_input():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20, 2, 2))
    cov = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(2)
    np.testing.assert_allclose(calibrated_covariance(cov, 1.0, 1.0, 1.0), cov, atol=1e-12)


def test_closed_form_size_and_axis_ratio_keep_the_axes():
    # eigenvalues 1 and 4 (major axis along R's first column): size sqrt(4) = 2, axis ratio 2;
    # exponents 0.5, reference 2 px²: size (2/2)^0.5 = 1, ratio 2^0.5 -> eigenvalues 1/sqrt2, sqrt2
    R = _rot(0.3)
    cov = R @ np.diag([4.0, 1.0]) @ R.T
    out = calibrated_covariance(cov[None], 0.5, 0.5, 2.0)[0]
    np.testing.assert_allclose(out, R @ np.diag([np.sqrt(2), 1 / np.sqrt(2)]) @ R.T, atol=1e-12)


def test_zero_magnitude_exponent_gives_unit_determinant():
    R = _rot(1.1)
    cov = np.stack([R @ np.diag([s * 9.0, s]) @ R.T for s in (0.3, 1.0, 40.0)])
    out = calibrated_covariance(cov, 0.0, 1.0, 5.0)
    np.testing.assert_allclose(np.linalg.det(out), 1.0, rtol=1e-10)
    np.testing.assert_allclose(out, np.broadcast_to(out[0], out.shape), atol=1e-9)  # the size no longer matters, the shape does


def test_fit_recovers_the_exponents_that_generated_the_errors():
    # moment covariances of random size, axis ratio and direction; true errors drawn from the
    # covariance that known exponents (0.3, 0.6) predict: the fit must find them (grid step 0.05)
    rng = np.random.default_rng(1)
    n = 40000
    size = np.exp(rng.uniform(np.log(0.2), np.log(50.0), n))
    ratio = np.exp(rng.uniform(0.0, np.log(10.0), n))
    theta = rng.uniform(0, np.pi, n)
    c, s = np.cos(theta), np.sin(theta)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], 1)
    cov = R @ (np.stack([size * ratio, size / ratio], 1)[:, :, None] * np.eye(2)) @ R.transpose(0, 2, 1)
    true = calibrated_covariance(cov, 0.3, 0.6, 1.0)
    err = np.einsum("nij,nj->ni", np.linalg.cholesky(true), rng.normal(size=(n, 2)))
    a, b, ref = fit_calibration(err, cov)
    assert abs(a - 0.3) <= 0.05 and abs(b - 0.6) <= 0.05
    assert ref == pytest.approx(np.median(size))


def test_fit_refuses_too_few_matches():
    with pytest.raises(SolverError, match="bins"):
        fit_calibration(np.zeros((10, 2)), np.broadcast_to(np.eye(2), (10, 2, 2)))


def test_config_defaults_per_kind_and_mode():
    # the defaults are the identity for every kind: not applied at all (calibrated_covariance would
    # return the input up to rounding)
    identity = {"magnitude_exponent": 1.0, "anisotropy_exponent": 1.0, "reference_px2": 1.0}
    assert CALIBRATION["learned"] == CALIBRATION["ncc"] == identity
    assert config_from_dict({"frontend": {"kind": "learned"}}).frontend.calibration_parameters() is None
    assert config_from_dict({"frontend": {"kind": "learned", "covariance": "constant"}}).frontend \
        .calibration_parameters() is None
    assert config_from_dict({"frontend": {"kind": "orb"}}).frontend.calibration_parameters() is None
    custom = config_from_dict({"frontend": {"kind": "learned", "calibration": {"magnitude_exponent": 0.3}}})
    assert custom.frontend.calibration_parameters() == (0.3, 1.0, 1.0)  # the keys left out: the default's
    assert config_from_dict({"frontend": {"kind": "ncc"}}).frontend.calibration_parameters() is None
    off = {"magnitude_exponent": 1, "anisotropy_exponent": 1, "reference_px2": 1}
    assert config_from_dict({"frontend": {"kind": "learned", "calibration": off}}).frontend \
        .calibration_parameters() is None


@pytest.mark.parametrize("calibration, words", [
    ({"exponent": 1.0}, ["frontend.calibration.exponent", "magnitude_exponent"]),
    ({"reference_px2": 0.0}, ["frontend.calibration.reference_px2", "> 0"]),
    ({"anisotropy_exponent": -1}, ["frontend.calibration.anisotropy_exponent", ">= 0"]),
    ({"magnitude_exponent": "big"}, ["frontend.calibration.magnitude_exponent"]),
])
def test_config_errors_name_the_key(calibration, words):
    with pytest.raises(ConfigError) as err:
        config_from_dict({"frontend": {"kind": "learned", "calibration": calibration}}, "vo.yaml")
    assert all(w in str(err.value) for w in words)


def test_vo_applies_the_calibration_to_its_tracker_measurements():
    from momentba_plugin.geometry.camera import PinholeCamera
    from momentba_plugin.vo.odometry import VisualOdometry
    from momentba_plugin.vo.tracking import track_into

    class Tracker:  # a similarity tracker's surface: kind, covariance mode, track()
        kind = "learned"
        covariance = type("Model", (), {"kind": "anisotropic"})()

        def track(self, ref, cur, kps, predicted=None):
            n = len(kps)
            cov = np.broadcast_to(np.diag([16.0, 1.0]), (n, 2, 2)).copy()
            return type("R", (), {"kps": kps + 1.0, "valid": np.ones(n, bool), "cov": cov})()

    cam = PinholeCamera(100.0, 100.0, 50.0, 40.0, 100, 80)
    cfg = config_from_dict({"frontend": {"kind": "learned", "calibration": {
        "magnitude_exponent": 0.5, "anisotropy_exponent": 0.5, "reference_px2": 4.0}}})
    vo = VisualOdometry(cam, cfg, tracker=Tracker())
    tf = track_into(vo.tracker, None, None, np.array([[30.0, 30.0]]), None, cam, 4.0, vo._calibration)
    # size sqrt(16) = 4 -> (4/4)^0.5 = 1; axis ratio 4 -> 2: eigenvalues 2 and 0.5 on the same axes
    np.testing.assert_allclose(tf.cov[0], np.diag([2.0, 0.5]), atol=1e-12)
    Tracker.covariance.kind = "constant"
    assert VisualOdometry(cam, cfg, tracker=Tracker())._calibration is None
