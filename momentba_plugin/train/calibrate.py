"""Calibration of the learned tracker's softmax temperature tau on held-out synthetic pairs (after training).

Pairs: homographic + photometric warps of procedural images drawn from a seed the training never
uses, at 240x320. For each pair, Shi-Tomasi keypoints of image A are tracked into B with the
tracker's final-level computation (window centred on the truth + a uniform +-4 px prediction error,
41x41 map). tau is fitted by `covariance.calibration.fit_tau` (the same fit as `momentba calibrate`)
with the tracker's default covariance settings (sigma_w, eig_min, eig_max of `TrackerOptions`) so
that the mean NEES e^T Sigma^-1 e of the inlier tracks (error <= 3 px) is 2. Inliers only, as
`momentba calibrate --population inliers`: the pairs have no validity gates (no forward-backward
check, no score threshold), so the gross errors here are tracks the tracker would mostly reject,
and the mean NEES of a heavy-tailed population is set by its few gross errors, not by the
localisation the covariance describes.
"""
from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from momentba_plugin.covariance import make_covariance
from momentba_plugin.covariance.calibration import Samples, fit_tau
from momentba_plugin.frontend.correlation import correlate, make_windows, sample_descriptors
from momentba_plugin.frontend.network import STRIDE, channels_last_unit
from momentba_plugin.frontend.tracker import TrackerOptions
from momentba_plugin.train.pairs import homography_pair
from momentba_plugin.train.procedural import procedural_image

INLIER_PX = 3.0


def held_out_tracks(net, *, seed: int, pairs: int, radius: int = 20, points: int = 128, progress=False) -> Samples:
    """Samples (responses (N, S, S), valid cells, truth in map cells) of held-out pairs."""
    resp_all, valid_all, truth_all = [], [], []
    with torch.inference_mode():
        for k in tqdm(range(pairs), desc="calibrate tau", disable=not progress):
            rng = np.random.default_rng([seed, k, 7])
            pair = homography_pair(rng, procedural_image(rng, 304, 384), (240, 320), points, border=8)
            _, da = net(torch.from_numpy(pair.image_a)[None, None])
            _, db = net(torch.from_numpy(pair.image_b)[None, None])
            a, b = channels_last_unit(da), channels_last_unit(db)
            inside = ((pair.points_b >= 8) & (pair.points_b <= [311, 231])).all(1)
            pa, pb = pair.points_a[inside], pair.points_b[inside]
            ref = sample_descriptors(a, pa, STRIDE, da.shape[-2:]).astype(np.float32)
            win = make_windows(pb + rng.uniform(-4, 4, pb.shape), radius, STRIDE, db.shape[-2:], (240, 320))
            resp_all.append(correlate(b, ref, win).astype(np.float32))
            valid_all.append(win.valid)
            truth_all.append(pb - win.origin + radius)
    return Samples(torch.from_numpy(np.concatenate(resp_all)), torch.from_numpy(np.concatenate(valid_all)),
                   np.concatenate(truth_all))


def calibrate_tau(net, *, seed: int, pairs: int = 48, progress=False):
    """Return (tau, report dict): tau with mean inlier NEES = 2 on `pairs` held-out pairs."""
    samples = held_out_tracks(net, seed=seed, pairs=pairs, progress=progress)
    opt = TrackerOptions()
    fit = fit_tau(samples, lambda t: make_covariance("anisotropic", tau=t, sigma_w=opt.sigma_w, eig_min=opt.eig_min,
                                                    eig_max=opt.eig_max), inlier_px=INLIER_PX, bounds=(0.002, 0.5))
    err = np.linalg.norm(np.nan_to_num(fit.errors, nan=np.inf), axis=1)
    report = {"tau_nees": float(fit.tau), "pairs": pairs, "tracks": int(len(err)), "inlier_px": INLIER_PX,
              "inlier_fraction": float(np.mean(err <= INLIER_PX)),
              "within_1px": float(np.mean(err <= 1.0)), "median_error_px": float(np.median(err)),
              "nees_mean": fit.summary["nees_mean"], "fraction_in_95": fit.summary["fraction_in_95"],
              "bracketed": fit.bracketed, "sigma_w": opt.sigma_w, "eig_min": opt.eig_min, "eig_max": opt.eig_max,
              "seed": seed}
    return fit.tau, report
