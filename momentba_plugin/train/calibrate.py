"""Calibration of the learned tracker's softmax temperature tau on held-out synthetic pairs.

Pairs: homographic + photometric warps of procedural images drawn from a seed the training never
uses, at 240x320. For each pair, Shi-Tomasi keypoints of image A are tracked into B with the
tracker's final-level computation (window centred on the truth + a uniform +-4 px prediction error,
41x41 map, the covariance step of `momentba_plugin.covariance`). mu does not depend on tau; Sigma
does, so tau is chosen on a log grid so that the mean NEES e^T Sigma^-1 e of the inlier tracks
(error <= 3 px; gross errors are the robust kernel's business) is 2, its expectation for a
calibrated 2-D Gaussian.
"""
from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from momentba_plugin.covariance import make_covariance
from momentba_plugin.covariance.nees import nees
from momentba_plugin.frontend.correlation import correlate, make_windows, sample_descriptors
from momentba_plugin.frontend.network import STRIDE, channels_last_unit
from momentba_plugin.train.pairs import homography_pair
from momentba_plugin.train.procedural import procedural_image

INLIER_PX = 3.0


def held_out_tracks(net, *, seed: int, pairs: int, radius: int = 20, points: int = 128, progress=False):
    """(responses (N, S, S), valid, errors-to-be (truth - origin + radius) (N, 2)) of held-out pairs."""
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
    return (torch.from_numpy(np.concatenate(resp_all)), torch.from_numpy(np.concatenate(valid_all)),
            np.concatenate(truth_all))


def model_nees(model, resp, valid, truth):
    """(NEES (N,), error px (N,)) of the covariance model's (mu, Sigma) against the true map position."""
    out = model.from_response(resp, valid)
    e = truth - out.mu.double().numpy()
    return nees(e, out.Sigma.double().numpy()), np.linalg.norm(e, axis=1)


def calibrate_tau(net, *, seed: int, pairs: int = 48, grid=np.geomspace(0.002, 0.5, 49), progress=False):
    """Return (tau, report dict) with mean inlier NEES closest to 2 (in log ratio)."""
    resp, valid, truth = held_out_tracks(net, seed=seed, pairs=pairs, progress=progress)
    means = []
    err = None
    for tau in grid:
        n, err = model_nees(make_covariance("anisotropic", tau=float(tau)), resp, valid, truth)
        means.append(float(np.mean(n[err <= INLIER_PX])) if (err <= INLIER_PX).any() else np.inf)
    best = int(np.argmin(np.abs(np.log(np.asarray(means) / 2.0))))
    tau = float(grid[best])
    report = {"pairs": pairs, "tracks": int(len(err)), "inlier_px": INLIER_PX,
              "inlier_fraction": float(np.mean(err <= INLIER_PX)),
              "within_1px": float(np.mean(err <= 1.0)), "median_error_px": float(np.median(err)),
              "nees_mean": means[best], "seed": seed}
    return tau, report
