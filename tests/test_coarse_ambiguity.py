"""The coarse levels' ambiguity covariance (frontend/coarse_ambiguity.py, TrackerOptions.coarse_ambiguity)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.coarse_ambiguity import ambiguity_covariance
from momentba_plugin.frontend.tracker import SimilarityTracker


def two_peak_map(size=25, chosen=(12, 12), other=(20, 5), gap=0.03):
    """A map whose only valid cells are the chosen one (response 1) and another (1 - gap)."""
    C = torch.zeros(1, size, size, dtype=torch.float64)
    valid = torch.zeros(1, size, size, dtype=torch.bool)
    for (x, y), value in ((chosen, 1.0), (other, 1.0 - gap)):
        C[0, y, x] = value
        valid[0, y, x] = True
    return C, valid


def test_two_cells_give_the_mixture_second_moment():
    tau, cell_px, gap = 0.02, 4.0, 0.03
    C, valid = two_peak_map(gap=gap)
    S = ambiguity_covariance(C, valid, torch.tensor([[12.0, 12.0]]), tau=tau, cell_px=cell_px)[0].numpy()
    p = math.exp(-gap / tau) / (1 + math.exp(-gap / tau))  # softmax mass of the other cell
    d = np.array([20 - 12, 5 - 12]) * cell_px  # px
    np.testing.assert_allclose(S, p * np.outer(d, d), rtol=1e-5)  # float32 probabilities


def test_mass_near_the_chosen_cell_and_invalid_cells_do_not_count():
    C, valid = two_peak_map(other=(14, 13))  # sqrt(5) < 2.5 cells away: the same mode
    S = ambiguity_covariance(C, valid, torch.tensor([[12.0, 12.0]]), tau=0.02, cell_px=2.0)
    assert S.abs().max() < 1e-9  # px^2: zero but for the rounding of the whole-map minus near-cell moments
    C, valid = two_peak_map()
    valid[0, 5, 20] = False  # the far cell masked
    C[0, 0, 0] = float("nan")  # NaN cells are ignored even where valid says yes
    valid[0, 0, 0] = True
    S = ambiguity_covariance(C, valid, torch.tensor([[12.0, 12.0]]), tau=0.02, cell_px=2.0)
    assert S.abs().max() < 1e-9


def test_a_map_without_valid_cells_gives_zero_not_nan():
    C = torch.rand(3, 9, 9)
    S = ambiguity_covariance(C, torch.zeros(3, 9, 9, dtype=torch.bool), torch.full((3, 2), 4.0), tau=0.02, cell_px=4.0)
    assert S.shape == (3, 2, 2) and torch.count_nonzero(S) == 0
    assert ambiguity_covariance(torch.zeros(0, 9, 9), None, torch.zeros(0, 2), tau=0.02, cell_px=1.0).shape == (0, 2, 2)


def stripes(h=160, w=240, period=16, seed=0):
    """A blurred noise tile `period` px wide repeated along x: every match is ambiguous along x by a
    multiple of `period` px, and not along y (the tile's rows all differ)."""
    tile = cv2.GaussianBlur(np.random.default_rng(seed).random((h, 3 * period)).astype(np.float32), (0, 0), 1.5)
    return np.ascontiguousarray(np.tile(tile[:, period:2 * period], (1, w // period)))  # the middle third: no seam


@pytest.mark.parametrize("kind", ["ncc", "learned"])
def test_a_match_one_period_off_gets_a_large_variance_along_the_repetition(kind):
    """A 40 px period: outside the final 41x41 map, inside the coarse levels' reach. A coarse level
    that moves the search onto the wrong period leaves a sharp final peak (small covariance); the
    coarse ambiguity covariance raises its variance along x, the repetition, to the eig_max clamp."""
    img = stripes(period=40)
    kps = np.array([[120.0, 80.0], [100.0, 60.0], [140.0, 100.0]])
    wrong_seen = 0
    for shift in (3, 8, 12):
        shifted = np.roll(img, shift, axis=1)
        off = SimilarityTracker(kind, coarse_ambiguity=0).track(img, shifted, kps)
        on = SimilarityTracker(kind, coarse_ambiguity=1.0).track(img, shifted, kps)
        np.testing.assert_array_equal(on.kps, off.kps)
        np.testing.assert_array_equal(on.valid, off.valid)
        assert off.valid.all()
        wrong = np.abs(off.kps[:, 0] - kps[:, 0] - shift) > 20  # a period off
        wrong_seen += wrong.sum()
        assert (off.cov[wrong, 0, 0] < 2.0).all()  # the final map alone is confident
        np.testing.assert_allclose(on.cov[wrong, 0, 0], 100.0, rtol=1e-3)  # eig_max, major axis along x
        assert (on.cov[wrong, 1, 1] < 0.15 * on.cov[wrong, 0, 0]).all()
        assert (on.cov[:, 0, 0] >= off.cov[:, 0, 0] - 1e-4).all()  # it only adds
    assert wrong_seen >= 1


def test_isotropic_takes_half_the_trace():
    img = stripes(period=40)
    kps, shifted = np.array([[120.0, 80.0], [100.0, 60.0]]), np.roll(img, 3, axis=1)
    iso = SimilarityTracker("ncc", covariance="isotropic", coarse_ambiguity=1.0).track(img, shifted, kps)
    iso_off = SimilarityTracker("ncc", covariance="isotropic").track(img, shifted, kps)
    np.testing.assert_allclose(iso.cov[:, 0, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(iso.cov[:, 0, 0], iso.cov[:, 1, 1])
    assert (iso.cov[:, 0, 0] > iso_off.cov[:, 0, 0] + 10.0).all()


def test_a_level_that_keeps_its_centre_adds_nothing():
    """With the search started at the true position (a perfect prediction) no coarse level moves,
    so the covariances equal those without the term, though every map sees the other periods."""
    img = stripes(period=40)
    kps = np.array([[120.0, 80.0], [100.0, 60.0], [140.0, 100.0]])
    shifted = np.roll(img, 12, axis=1)
    predicted = kps + [12.0, 0.0]
    off = SimilarityTracker("learned", coarse_ambiguity=0).track(img, shifted, kps, predicted)
    on = SimilarityTracker("learned", coarse_ambiguity=1.0).track(img, shifted, kps, predicted)
    np.testing.assert_array_equal(on.cov, off.cov)


def test_off_by_default():
    img = stripes(period=40)
    kps, shifted = np.array([[120.0, 80.0], [100.0, 60.0]]), np.roll(img, 3, axis=1)
    for kind in ("ncc", "learned"):
        default = SimilarityTracker(kind).track(img, shifted, kps)
        off = SimilarityTracker(kind, coarse_ambiguity=0).track(img, shifted, kps)
        np.testing.assert_array_equal(default.cov, off.cov)


def test_constant_covariances_stay_constant_and_negative_weight_is_refused():
    img = stripes()
    res = SimilarityTracker("ncc", covariance="constant", coarse_ambiguity=1.0).track(img, np.roll(img, 3, axis=1),
                                                                                      np.array([[120.0, 80.0]]))
    np.testing.assert_allclose(res.cov[0], np.eye(2))
    with pytest.raises(ConfigError, match="coarse_ambiguity"):
        SimilarityTracker("ncc", coarse_ambiguity=-1.0)
