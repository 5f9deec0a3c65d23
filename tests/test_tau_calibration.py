"""Fitting tau (covariance/calibration.py) and `momentba calibrate` with the trackers' own responses."""
import numpy as np
import pytest
import torch
import yaml

from momentba_plugin.cli import main
from momentba_plugin.commands.calibrate import sequence_samples, track_samples
from momentba_plugin.covariance import locate_peaks, make_covariance
from momentba_plugin.covariance.calibration import Samples, fit_tau, match_errors, population_mask, sample_peaks
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.tracker import SimilarityTracker
from momentba_plugin.io import load_sequence
from momentba_plugin.vo.config import load_config

SIGMA_W = 15.0


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: with other jobs on the cores, two OpenMP threads make the fits 10x+ slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def gaussian_samples(tau0: float, n: int = 1500, seed: int = 0):
    """Maps C = tau0 * log N(x; m, S) (41x41) with random anisotropic S and off-grid m, and true
    positions drawn from N(m, S_eff), S_eff = (S^-1 + I / sigma_w^2)^-1: the moment covariance at
    tau = tau0 (closed form), so the fit must return tau0."""
    rng = np.random.default_rng(seed)
    lam = rng.uniform(0.5, 6.0, (n, 2))
    a = rng.uniform(0, np.pi, n)
    V = np.stack([np.stack([np.cos(a), -np.sin(a)], 1), np.stack([np.sin(a), np.cos(a)], 1)], 1)
    S = V @ (lam[:, :, None] * np.eye(2)) @ V.transpose(0, 2, 1)
    m = 20.0 + rng.uniform(-0.4, 0.4, (n, 2))
    y, x = np.mgrid[0:41, 0:41].astype(np.float64)
    d = np.stack([x, y], -1)[None] - m[:, None, None, :]  # (n, 41, 41, 2)
    Si = np.linalg.inv(S)
    C = -0.5 * tau0 * np.einsum("nhwi,nij,nhwj->nhw", d, Si, d)
    S_eff = np.linalg.inv(Si + np.eye(2) / SIGMA_W**2)
    truth = m + np.einsum("nij,nj->ni", np.linalg.cholesky(S_eff), rng.standard_normal((n, 2)))
    return Samples(torch.from_numpy(C.astype(np.float32)), None, truth), m  # float32, as the trackers give


def model(tau):
    return make_covariance("anisotropic", tau=tau, sigma_w=SIGMA_W, eig_min=1e-4, eig_max=1e4)


@pytest.mark.parametrize("tau0", [0.01, 0.2])
def test_fit_tau_recovers_the_temperature_of_gaussian_maps(tau0):
    samples, m = gaussian_samples(tau0)
    fit = fit_tau(samples, model)
    assert fit.bracketed and fit.population.all()
    assert fit.tau == pytest.approx(tau0, rel=0.08)  # mean of 1500 chi^2_2: 2.6% std
    assert fit.summary["nees_mean"] == pytest.approx(2.0, rel=1e-3)
    assert fit.summary["fraction_in_95"] == pytest.approx(0.95, abs=0.015)
    np.testing.assert_allclose(fit.errors, locate_peaks(samples.response).mu.numpy() - samples.truth)
    # the quadratic peak fit is exact here, unless a rotated, elongated peak puts the integer argmax one
    # cell off m (the offset is then clamped to 0.5)
    exact = np.abs(fit.errors + samples.truth - m).max(1) < 1e-6
    assert exact.mean() > 0.97


def test_fit_tau_over_inliers_only_uses_errors_within_the_bound():
    samples, _ = gaussian_samples(0.05, n=500, seed=1)
    fit = fit_tau(samples, model, inlier_px=1.0)
    norm = np.linalg.norm(fit.errors, axis=1)
    np.testing.assert_array_equal(fit.population, norm <= 1.0)
    assert fit.summary["n"] == int((norm <= 1.0).sum())
    assert fit.tau < 0.05  # a truncated error distribution needs a sharper softmax for mean NEES 2


def test_fit_tau_says_when_the_target_cannot_be_reached():
    samples, m = gaussian_samples(0.05, n=200, seed=2)
    exact = Samples(samples.response, None, m)  # zero error: NEES 0 at every tau
    fit = fit_tau(exact, model, bounds=(1e-3, 1.0))
    assert not fit.bracketed and fit.tau == pytest.approx(1e-3)
    with pytest.raises(ConfigError, match="population"):
        fit_tau(exact, model, inlier_px=-1.0)


def test_samples_select_concat_keep_meta_and_refuse_mixed_cells():
    samples, _ = gaussian_samples(0.05, n=10, seed=3)
    samples.meta["label"] = np.arange(10)
    both = Samples.concat([samples.select(np.arange(10) < 4), samples.select(np.arange(10) >= 4)])
    np.testing.assert_array_equal(both.meta["label"], np.arange(10))
    torch.testing.assert_close(both.response, samples.response)
    with pytest.raises(ConfigError, match="cell sizes"):
        Samples.concat([samples, Samples(samples.response, None, samples.truth, dict(samples.meta), cell_size=2.0)])


def test_population_mask_drops_maps_without_estimate():
    e = np.array([[0.5, 0.0], [np.nan, np.nan], [3.0, 4.0]])
    assert population_mask(e).tolist() == [True, False, True]
    assert population_mask(e, 4.9).tolist() == [True, False, False]


@pytest.mark.parametrize("kind", ["ncc", "learned"])
def test_track_samples_are_the_trackers_own_maps(kind):
    """Shifted smooth texture (truth = shift): the samples hold exactly the tracker's final maps."""
    import cv2

    rng = np.random.default_rng(4)
    big = cv2.GaussianBlur(rng.uniform(0, 1, (260, 340)).astype(np.float32), (0, 0), 2.0)
    shift = np.array([3.0, -2.0])
    a, b = big[10:250, 10:330], big[12:252, 7:327]  # b(x) = a(x - shift): content moves by +shift
    tracker = SimilarityTracker(kind, num_features=120, coarse_ambiguity=0)  # Sigma from the final map alone
    kps = tracker.detect(a)
    s = track_samples(tracker, a, b, kps, kps + shift, labels=np.full(len(kps), 3))
    res = tracker.track(a, b, kps)
    R = tracker.options.search_radius
    np.testing.assert_array_equal(s.meta["tracker_valid"], res.valid)
    valid = s.valid.numpy()
    np.testing.assert_array_equal(s.response.numpy()[valid], res.response[valid])
    peaks = sample_peaks(s)  # about the tracker's own matches (learned: after its sub-pixel refinement)
    e = match_errors(s, peaks)
    np.testing.assert_allclose((e + s.truth + res.origin - R)[res.valid], res.kps[res.valid], atol=1e-4)
    np.testing.assert_allclose(tracker.covariance.covariance_at(peaks).Sigma.double().numpy()[res.valid],
                               res.cov[res.valid], rtol=1e-4, atol=1e-5)
    with torch.inference_mode():
        map_mu = locate_peaks(s.response, s.valid).mu.double().numpy()
    moved = np.linalg.norm(map_mu - peaks.mu.double().numpy(), axis=1)[res.valid]
    assert (moved.max() < 1e-5) if kind == "ncc" else (np.median(moved) > 0.05)  # only learned refines
    assert res.valid.sum() > 20 and np.median(np.linalg.norm(e[res.valid], axis=1)) < 1.0
    assert s.meta["in_window"].all() and (s.meta["label"] == 3).all()


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "tau.yaml"
    assert main(["calibrate", "synthetic:room:3:3", "--tracker", "ncc", "--max-frames", "3", "--features", "150",
                 "--out", str(out), "--quiet"]) == 0
    return out


def test_sequence_samples_take_the_pairs_start_and_stride_name():
    from momentba_plugin.errors import DatasetError

    tracker = SimilarityTracker("ncc", 40)
    seq = load_sequence("synthetic:room:7:3")
    s = sequence_samples(seq, tracker, max_frames=6, start=1, stride=3)  # frames 1..6: pairs (1, 2) and (4, 5)
    assert set(s.meta["source"]) == {f"{seq.name}:1", f"{seq.name}:4"}
    every = sequence_samples(seq, tracker, max_frames=3, start=4)  # pairs (4, 5), (5, 6)
    assert set(every.meta["source"]) == {f"{seq.name}:4", f"{seq.name}:5"}
    mine = every.meta["source"] == f"{seq.name}:4"
    np.testing.assert_array_equal(every.truth[mine], s.truth[s.meta["source"] == f"{seq.name}:4"])
    with pytest.raises(DatasetError, match="no frame pair"):
        sequence_samples(seq, tracker, max_frames=5, start=6)
    with pytest.raises(ConfigError, match="stride"):
        sequence_samples(seq, tracker, max_frames=5, stride=0)


def test_calibrate_writes_a_vo_config_the_tracker_loads(calibrated):
    cfg = load_config(calibrated)
    assert cfg.frontend.kind == "ncc" and cfg.frontend.covariance == "anisotropic"
    report = yaml.safe_load(calibrated.with_name("tau.report.yaml").read_text())
    opts = cfg.frontend.options
    assert opts["tau"] == report["tau"] and 1e-3 < opts["tau"] < 3.0 and report["bracketed"]
    tracker = SimilarityTracker(cfg.frontend.kind, report["features"], covariance=cfg.frontend.covariance, **opts)
    assert tracker.tau == opts["tau"] and tracker.covariance.eig_min == opts["eig_min"] == 0.25
    # the tracker built from the file, on the same frames: mean NEES of its valid tracks is 2 (np.linalg.inv)
    s = sequence_samples(load_sequence("synthetic:room:3:3"), tracker, max_frames=3)
    with torch.inference_mode():
        res = tracker.covariance.from_response(s.response, s.valid)
    e = res.mu.double().numpy() - s.truth
    keep = s.meta["tracker_valid"] & s.meta["in_window"]
    q = np.einsum("ni,nij,nj->n", e[keep], np.linalg.inv(res.Sigma.double().numpy()[keep]), e[keep])
    assert q.mean() == pytest.approx(2.0, rel=1e-3) and len(q) == report["populations"]["valid"]["n"] > 100
    assert {"inliers", "valid"} == set(report["populations"]) and len(report["sigma_w_sensitivity"]) == 2


def test_covstats_reads_the_calibration(calibrated, capsys):
    assert main(["covstats", "synthetic:room:2:3", "--max-frames", "2", "--features", "60", "--calibration",
                 str(calibrated), "--quiet"]) == 0
    tau = load_config(calibrated).frontend.options["tau"]
    assert f"tau={tau:g}" in capsys.readouterr().out


def test_training_calibration_uses_the_same_fit_on_inliers():
    """train/calibrate.py (after `momentba train descriptors`): mean NEES 2 over the held-out tracks within
    3 px, with the tracker's covariance settings, checked with np.linalg.inv."""
    from momentba_plugin.frontend.learned import load_network
    from momentba_plugin.frontend.tracker import TrackerOptions
    from momentba_plugin.train.calibrate import INLIER_PX, calibrate_tau, held_out_tracks

    net, _ = load_network()
    tau, report = calibrate_tau(net, seed=10_000, pairs=4)
    assert report["bracketed"] and 0.002 < tau < 0.5
    opt = TrackerOptions()
    assert (report["eig_min"], report["eig_max"], report["sigma_w"]) == (opt.eig_min, opt.eig_max, opt.sigma_w)
    s = held_out_tracks(net, seed=10_000, pairs=4)
    with torch.inference_mode():
        res = make_covariance(tau=tau, sigma_w=opt.sigma_w, eig_min=opt.eig_min, eig_max=opt.eig_max).from_response(
            s.response, s.valid)
    e = res.mu.double().numpy() - s.truth
    inl = np.linalg.norm(e, axis=1) <= INLIER_PX
    q = np.einsum("ni,nij,nj->n", e[inl], np.linalg.inv(res.Sigma.double().numpy()[inl]), e[inl])
    assert q.mean() == pytest.approx(2.0, rel=1e-3) and report["inlier_fraction"] == pytest.approx(inl.mean())
