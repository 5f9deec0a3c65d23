"""The learned tracker's full-resolution NCC refinement of its stride-2 matches (TrackerOptions.refine_radius).

Ground truth is geometric: an image pair related by a known odd integer translation, where the
stride-2 descriptor peak is pixel-locked and a full-resolution NCC peak is exact.
"""
import numpy as np
import pytest

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend import SimilarityTracker
from test_frontend import inside, shifted_pair

pytestmark = pytest.mark.numerics  # float32 correlations: make test-isa re-runs them on SSE-only code paths

SHIFT = (3, -1)


@pytest.fixture(scope="module")
def tracks():
    a, b = shifted_pair(SHIFT)
    out = {}
    for radius in (0, 2):
        # the final map's covariance alone (the coarse levels' term is tests/test_coarse_ambiguity.py's)
        tracker = SimilarityTracker("learned", 300, refine_radius=radius, coarse_ambiguity=0)
        kps = tracker.detect(a)
        kps = kps[inside(kps, SHIFT)]
        res = tracker.track(a, b, kps)
        out[radius] = (tracker, kps, res, np.linalg.norm(res.kps - (kps + SHIFT), axis=1)[res.valid])
    return a, b, out


def test_refinement_makes_odd_shifts_sub_pixel_exact(tracks):
    _, _, out = tracks
    assert SimilarityTracker("learned").refine_radius == 2  # on by default for learned
    coarse, fine = out[0][3], out[2][3]
    assert len(fine) > 100 and len(fine) >= 0.9 * len(coarse)
    # the reference: the ncc tracker, whose final map is a full-resolution NCC search, on the same keypoints
    a, b, _ = tracks
    kps = out[2][1]
    ncc = SimilarityTracker("ncc", 300).track(a, b, kps)
    ncc_err = np.linalg.norm(ncc.kps - (kps + SHIFT), axis=1)[ncc.valid]
    assert np.median(fine) < 0.15 and abs(np.median(fine) - np.median(ncc_err)) < 0.03
    assert np.median(fine) < np.median(coarse) / 3


def test_covariance_is_taken_about_the_refined_match(tracks):
    _, _, out = tracks
    tracker, kps, res, _ = out[2]
    R = tracker.options.search_radius
    mu = res.kps - res.origin + R  # the refined match in map cells
    from momentba_plugin.covariance import locate_peaks
    import torch
    from dataclasses import replace

    peaks = locate_peaks(torch.from_numpy(res.response))
    Sigma = tracker.covariance.covariance_at(replace(peaks, mu=torch.from_numpy(mu).float())).Sigma.double().numpy()
    v = res.valid
    np.testing.assert_allclose(res.cov[v], Sigma[v], rtol=2e-3, atol=2e-3)


def test_a_match_off_by_more_than_the_radius_is_left_alone(tracks):
    a, b, out = tracks
    tracker, kps, res, _ = out[2]
    R = tracker.options.search_radius
    ref, cur = tracker.prepare(a), tracker.prepare(b)
    true_cells = kps + SHIFT - res.origin + R
    off = true_cells + [4.0, 0.0]  # 4 px from the truth: the 5x5 NCC peak sits on its border
    np.testing.assert_array_equal(tracker._refine_subpixel(ref, cur, kps, res.origin, off), off)
    # from anywhere within the radius the same 3x3 cells around the NCC peak are fitted: the same answer
    exact = tracker._refine_subpixel(ref, cur, kps, res.origin, true_cells)
    near = tracker._refine_subpixel(ref, cur, kps, res.origin, true_cells + [0.6, -0.4])
    np.testing.assert_allclose(near, exact, atol=1e-4)  # float32 NCC of two windows
    assert np.median(np.linalg.norm(exact - true_cells, axis=1)) < 0.15


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_bad_refine_radius_is_a_config_error(bad):
    with pytest.raises(ConfigError, match="refine_radius"):
        SimilarityTracker("learned", refine_radius=bad)


def test_ncc_refuses_a_refinement_of_itself():
    assert SimilarityTracker("ncc").refine_radius == 0
    with pytest.raises(ConfigError, match="refine_radius"):
        SimilarityTracker("ncc", refine_radius=2)
