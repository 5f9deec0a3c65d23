"""NCC response maps against OpenCV (matchTemplate TM_CCOEFF_NORMED, getRectSubPix) and the map convention."""
import cv2
import numpy as np
import pytest
import torch

from momentba_plugin.covariance import CovFlag, covariance_from_response
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.image import to_grey_float32
from momentba_plugin.frontend.ncc_response import NccImage, ncc_maps, ncc_response_maps, response_origin, sample_patches

pytestmark = pytest.mark.numerics  # float32 correlations: make test-isa re-runs them on SSE-only code paths


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(1)
    ref = cv2.GaussianBlur(rng.uniform(0, 255, (160, 200)).astype(np.float32), (0, 0), 1.5)
    cur = np.roll(ref, (3, -2), axis=(0, 1))  # content moves 2 px left, 3 px down
    return ref.astype(np.uint8), cur.astype(np.uint8)


def test_matches_opencv_match_template(images):
    ref, cur = images
    pts = np.array([[60.0, 50.0], [100.0, 80.0], [140.0, 110.0], [45.0, 120.0]])
    centres = pts + np.array([[1.2, -0.7], [0.0, 0.0], [-3.4, 2.5], [2.0, 1.0]])
    resp, valid = ncc_response_maps(ref, cur, pts, centres)
    assert resp.shape == (4, 41, 41) and resp.dtype == torch.float32 and valid.all()
    for i, (x, y) in enumerate(pts.astype(int)):
        tmpl = ref[y - 4:y + 5, x - 4:x + 5].astype(np.float32)
        ox, oy = response_origin(centres[i:i + 1])[0]
        region = cur[oy - 4:oy + 41 + 4, ox - 4:ox + 41 + 4].astype(np.float32)
        expected = cv2.matchTemplate(region, tmpl, cv2.TM_CCOEFF_NORMED)
        np.testing.assert_allclose(resp[i].numpy(), expected, atol=2e-3)
        # the true match (x - 2, y + 3) is the maximum, at its map cell
        iy, ix = np.unravel_index(resp[i].numpy().argmax(), (41, 41))
        assert (ox + ix, oy + iy) == (x - 2, y + 3)


def test_bilinear_reference_patch_equals_opencv_get_rect_sub_pix(images):
    ref, _ = images
    img = ref.astype(np.float32)
    pts = np.array([[50.3, 40.7], [99.5, 77.25], [120.9, 30.1]])
    patches, inside = sample_patches(torch.from_numpy(img), pts, 4)
    assert inside.all()
    for p, patch in zip(pts, patches.numpy()):
        expected = cv2.getRectSubPix(img, (9, 9), (float(p[0]), float(p[1])))
        np.testing.assert_allclose(patch, expected, atol=0.05)  # OpenCV uses fixed-point weights


def test_cells_whose_patch_leaves_the_image_are_invalid(images):
    ref, cur = images
    pts = np.array([[60.0, 60.0], [60.0, 60.0], [2.0, 60.0]])
    centres = np.array([[10.0, 60.0], [190.0, 150.0], [60.0, 60.0]])
    resp, valid = ncc_response_maps(ref, cur, pts, centres)
    # centre x 10: cell x is image column 10 - 20 + x; patch fits when column - 4 >= 0 -> x >= 14
    np.testing.assert_array_equal(valid[0].any(0).numpy(), np.arange(41) >= 14)
    assert valid[0].any(1).all()  # every row fits (image rows 40 to 80)
    # bottom-right corner of a 200x160 image: column <= 195 -> x <= 25; row <= 155 -> y <= 25
    np.testing.assert_array_equal(valid[1].numpy(), (np.arange(41)[:, None] <= 25) & (np.arange(41)[None] <= 25))
    assert not valid[2].any()  # reference patch leaves the reference image
    assert (resp[~valid] == 0).all() and resp.abs().max() <= 1.0


def test_textureless_patch_gives_a_flat_map_flagged_by_the_covariance(images):
    ref, cur = images
    ref = ref.copy()
    ref[20:40, 20:40] = 128
    resp, valid = ncc_response_maps(ref, cur, np.array([[30.0, 30.0]]), np.array([[80.0, 80.0]]))
    assert (resp == 0).all() and valid.all()
    res = covariance_from_response(resp, valid=valid, tau=0.02, eig_min=0.01, eig_max=100.0)
    assert res.flags[0] & CovFlag.FLAT


def test_bad_arguments(images):
    ref, cur = images
    with pytest.raises(ConfigError, match="centres"):
        ncc_response_maps(ref, cur, np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ConfigError, match="patch_radius"):
        ncc_response_maps(ref, cur, np.zeros((1, 2)), np.zeros((1, 2)), patch_radius=0)
    resp, valid = ncc_response_maps(ref, cur, np.zeros((0, 2)), np.zeros((0, 2)))
    assert resp.shape == (0, 41, 41) and valid.shape == (0, 41, 41)


def _ncc_float64(ref, cur, pt, centre, p, R):
    """Brute-force float64 NCC map and validity (reference patch at an integer point), loops over cells."""
    x, y = int(pt[0]), int(pt[1])
    T = ref[y - p:y + p + 1, x - p:x + p + 1]
    T = T - T.mean()
    ox, oy = np.rint(centre).astype(int) - R
    H, W = cur.shape
    out = np.zeros((2 * R + 1, 2 * R + 1))
    valid = np.zeros(out.shape, bool)
    for j in range(2 * R + 1):
        for i in range(2 * R + 1):
            cx, cy = ox + i, oy + j
            if cx - p < 0 or cy - p < 0 or cx + p > W - 1 or cy + p > H - 1:
                continue
            valid[j, i] = True
            I = cur[cy - p:cy + p + 1, cx - p:cx + p + 1]
            I = I - I.mean()
            d = np.sqrt((T * T).sum() * (I * I).sum())
            out[j, i] = (T * I).sum() / d if d > 0 else 0.0
    return out, valid


@pytest.mark.parametrize("p, R", [(4, 20), (1, 3), (2, 6)])
def test_matches_a_float64_brute_force_reference(p, R):
    # a low-contrast float image (texture std about 0.6 grey levels on a level of 204): float32 sums
    # must stay accurate (without conditioning or float64 patch norms the error is 1e-2)
    rng = np.random.default_rng(7)
    ref = (0.8 + 1e-2 * cv2.GaussianBlur(rng.standard_normal((90, 120)), (0, 0), 1.2)).astype(np.float32)
    cur = np.roll(ref, (2, 1), axis=(0, 1))
    pts = np.array([[30.0, 30.0], [60.0, 45.0], [100.0, 70.0], [7.0, 8.0]])
    centres = pts + np.array([[1.0, 2.0], [0.4, -3.6], [15.0, 12.0], [-6.0, -7.0]])  # the last two are cut by the border
    resp, valid = ncc_response_maps(ref, cur, pts, centres, p, R)
    for i in range(len(pts)):
        expected, inside = _ncc_float64(ref.astype(np.float64), cur.astype(np.float64), pts[i], centres[i], p, R)
        np.testing.assert_allclose(resp[i].numpy(), expected, atol=3e-4)
        np.testing.assert_array_equal(valid[i].numpy(), inside)
    assert not valid[3].all() and (resp[~valid] == 0).all()


def test_prepared_images_give_the_same_maps_and_check_the_patch_radius(images):
    ref, cur = images
    pts = np.array([[60.3, 50.8], [100.0, 80.0], [3.0, 3.0]])
    centres = pts + 2.6
    expected, valid = ncc_response_maps(ref, cur, pts, centres, patch_radius=3, search_radius=7)
    a = NccImage(to_grey_float32(ref), 3)
    b = NccImage(to_grey_float32(cur), 3)
    for radius in (12, 7):  # a larger window first: the padded copies are reused, not re-cut
        resp, v = ncc_maps(a, b, pts, centres, radius)
    np.testing.assert_array_equal(v.numpy(), valid.numpy())
    np.testing.assert_allclose(resp.numpy(), expected.numpy(), atol=1e-6)
    with pytest.raises(ConfigError, match="patch radii"):
        ncc_maps(a, NccImage(to_grey_float32(cur), 4), pts, centres, 7)


def test_patches_beyond_the_border_repeat_the_edge_pixels(images):
    ref, _ = images
    img = ref.astype(np.float32)
    pts = np.array([[-50.0, 20.5], [1.25, 158.5], [400.0, 900.0]])
    patches, inside = sample_patches(torch.from_numpy(img), pts, 2)
    assert not inside.any()
    H, W = img.shape
    k = np.arange(-2, 3)
    for p, patch in zip(pts, patches.numpy()):  # bilinear on clipped coordinates
        x0, y0 = np.floor(p).astype(int)
        fx, fy = p - np.floor(p)
        c = lambda dx, dy: img[np.clip(y0 + k + dy, 0, H - 1)][:, np.clip(x0 + k + dx, 0, W - 1)]
        expected = (c(0, 0) * (1 - fx) + c(1, 0) * fx) * (1 - fy) + (c(0, 1) * (1 - fx) + c(1, 1) * fx) * fy
        np.testing.assert_allclose(patch, expected, atol=1e-4)
