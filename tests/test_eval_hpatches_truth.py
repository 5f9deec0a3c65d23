"""eval/hpatches_truth.py: the residual field finds a known error of a homography, and the correction
field recovers a known polynomial field."""

import cv2
import numpy as np
import pytest

from conftest import load_script

@pytest.fixture(scope="module")
def ht():
    return load_script("eval/hpatches_truth.py")


def textured(shape, seed=0):
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 2.0)
    return (255 * (noise - noise.min()) / np.ptp(noise)).astype(np.float32)


def test_residual_field_measures_a_shifted_homography(ht):
    img1 = textured((240, 320))
    c, s = np.cos(np.radians(5)), np.sin(np.radians(5))
    H_true = np.array([[c, -s, 12.0], [s, c, -7.0], [1e-5, 0.0, 1.0]])
    imgk = cv2.warpPerspective(img1, H_true, (320, 240), flags=cv2.INTER_CUBIC)
    shift = np.array([0.7, -0.4])
    H_file = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1.0]]) @ H_true
    points, residuals = ht.residual_field(img1, imgk, H_file, corners=300)
    assert len(points) > 50
    # content H_file puts at y lies in image k at y - shift
    np.testing.assert_allclose(np.median(residuals, axis=0), -shift, atol=0.1)
    # and with the exact homography the residuals vanish
    _, exact = ht.residual_field(img1, imgk, H_true, corners=300)
    assert np.median(np.linalg.norm(exact, axis=1)) < 0.1


def test_fit_field_recovers_a_cubic_field(ht):
    rng = np.random.default_rng(1)
    shape = (480, 640)
    points = rng.uniform([0, 0], [640, 480], (400, 2))
    coef = rng.normal(0, 0.5, (10, 2))
    field = ht.field_basis(points, 3, shape) @ coef
    np.testing.assert_allclose(ht.fit_field(points, field, 3, shape), coef, atol=1e-9)
    noisy = field.copy()
    noisy[:20] += 8.0  # a few gross residuals: the Huber weights bound their pull
    error = lambda c: np.median(np.linalg.norm(ht.field_basis(points, 3, shape) @ c - field, axis=1))
    robust, plain = ht.fit_field(points, noisy, 3, shape), ht.fit_field(points, noisy, 3, shape, rounds=1)
    assert error(robust) < 0.1 < error(plain)
