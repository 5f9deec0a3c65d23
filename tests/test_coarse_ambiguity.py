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
    np.testing.assert_allclose(S, p * np.outer(d, d), rtol=1e-9)


def test_mass_near_the_chosen_cell_and_invalid_cells_do_not_count():
    C, valid = two_peak_map(other=(14, 13))  # sqrt(5) < 2.5 cells away: the same mode
    S = ambiguity_covariance(C, valid, torch.tensor([[12.0, 12.0]]), tau=0.02, cell_px=2.0)
    assert torch.count_nonzero(S) == 0
    C, valid = two_peak_map()
    valid[0, 5, 20] = False  # the far cell masked
    C[0, 0, 0] = float("nan")  # NaN cells are ignored even where valid says yes
    valid[0, 0, 0] = True
    S = ambiguity_covariance(C, valid, torch.tensor([[12.0, 12.0]]), tau=0.02, cell_px=2.0)
    assert torch.count_nonzero(S) == 0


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
def test_tracker_adds_it_along_the_repetition_and_nothing_when_off(kind):
    """A 40 px period: outside the final 41x41 map, inside the coarse levels' reach. The final map
    sees one mode (small covariance) whether or not the coarse level chose the right period; the
    coarse ambiguity covariance raises the variance along x, the repetition, to the eig_max clamp."""
    img, shift = stripes(period=40), 3
    kps = np.array([[120.0, 80.0], [100.0, 60.0], [140.0, 100.0]])
    shifted = np.roll(img, shift, axis=1)
    off = SimilarityTracker(kind).track(img, shifted, kps)
    on = SimilarityTracker(kind, coarse_ambiguity=1.0).track(img, shifted, kps)
    np.testing.assert_array_equal(on.kps, off.kps)
    np.testing.assert_array_equal(on.valid, off.valid)
    assert off.valid.all() and (off.cov[:, 0, 0] < 2.0).all()
    if kind == "ncc":  # the motivating case: a confident match one period off
        assert (np.abs(off.kps[:, 0] - kps[:, 0] - (shift - 40)) < 1.0).all()
    np.testing.assert_allclose(on.cov[:, 0, 0], 100.0, rtol=1e-4)  # eig_max (the major axis within a degree of x)
    assert (on.cov[:, 1, 1] - off.cov[:, 1, 1] < 0.15 * (on.cov[:, 0, 0] - off.cov[:, 0, 0])).all()
    iso = SimilarityTracker(kind, covariance="isotropic", coarse_ambiguity=1.0).track(img, shifted, kps)
    iso_off = SimilarityTracker(kind, covariance="isotropic").track(img, shifted, kps)
    np.testing.assert_allclose(iso.cov[:, 0, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(iso.cov[:, 0, 0], iso.cov[:, 1, 1])
    assert (iso.cov[:, 0, 0] > iso_off.cov[:, 0, 0] + 10.0).all()


def test_constant_covariances_stay_constant_and_negative_weight_is_refused():
    img = stripes()
    res = SimilarityTracker("ncc", covariance="constant", coarse_ambiguity=1.0).track(img, np.roll(img, 3, axis=1),
                                                                                      np.array([[120.0, 80.0]]))
    np.testing.assert_allclose(res.cov[0], np.eye(2))
    with pytest.raises(ConfigError, match="coarse_ambiguity"):
        SimilarityTracker("ncc", coarse_ambiguity=-1.0)
