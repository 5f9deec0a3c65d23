"""Fitting the softmax temperature tau from matches with ground truth: mean NEES = 2.

The one implementation behind `momentba calibrate` (the tracker's own responses on sequences with
depth + poses), the learned tracker's calibration after training (`train/calibrate.py`, held-out
synthetic pairs) and `eval/covariance_quality.py`.

Samples are response maps with the true match position in map cells. The sub-pixel match mu does
not depend on tau, so the error e = (mu - truth) * cell_size px is fixed, and so is the population
the mean is taken over (all samples, or the inliers |e| <= inlier_px). Sigma(tau) grows with tau, so
the mean NEES e^T Sigma^-1 e falls as tau grows: a log-spaced grid brackets the crossing of the
target (2, the mean of chi^2 with 2 dof) and bisection in log tau refines it.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from momentba_plugin.covariance.model import Peaks, locate_peaks
from momentba_plugin.covariance.nees import nees, nees_summary
from momentba_plugin.errors import ConfigError

log = logging.getLogger(__name__)

#: default search interval of tau (response units): NCC fits ~0.03, the learned descriptor ~0.01
TAU_BOUNDS = (1e-3, 3.0)


@dataclass
class Samples:
    """N response maps with ground truth.

    response: (N, H, W) float torch maps; valid: (N, H, W) bool torch mask of the cells inside the
    image (or None); truth: (N, 2) float64 true match position in map cells (x = column, y = row);
    meta: per-sample numpy arrays (N, ...) carried along by `select` / `concat` (e.g. the tracker's
    validity, texture labels, the source of each sample); cell_size: full-resolution px per map cell
    (the covariance model must use the same).
    """

    response: torch.Tensor
    valid: torch.Tensor | None
    truth: np.ndarray
    meta: dict = field(default_factory=dict)
    cell_size: float = 1.0

    def __len__(self) -> int:
        return len(self.truth)

    def select(self, keep) -> "Samples":
        keep = np.asarray(keep)
        k = torch.from_numpy(keep)
        return Samples(self.response[k], None if self.valid is None else self.valid[k], self.truth[keep],
                       {name: v[keep] for name, v in self.meta.items()}, self.cell_size)

    @staticmethod
    def concat(parts) -> "Samples":
        parts = list(parts)
        if not parts:
            raise ConfigError("Samples.concat: expected at least one part")
        if len({p.cell_size for p in parts}) > 1:
            raise ConfigError(f"Samples.concat: parts with different cell sizes {sorted({p.cell_size for p in parts})}")
        valid = None if any(p.valid is None for p in parts) else torch.cat([p.valid for p in parts])
        meta = {name: np.concatenate([p.meta[name] for p in parts]) for name in parts[0].meta}
        return Samples(torch.cat([p.response for p in parts]), valid, np.concatenate([p.truth for p in parts]), meta,
                       parts[0].cell_size)


@dataclass
class TauFit:
    """Result of `fit_tau`: the parameter, the NEES summary over the population at it, whether the
    grid bracketed the target, the population mask (N,) it was averaged over and the errors (N, 2)
    px of every sample (NaN where a map gave no estimate)."""

    tau: float
    summary: dict
    bracketed: bool
    population: np.ndarray
    errors: np.ndarray


def sample_peaks(samples: Samples) -> Peaks:
    """`locate_peaks` of the samples' maps, with mu set to the tracker's own matches where the samples
    record them (meta 'tracker_mu', map cells; `momentba calibrate`'s track_samples): the covariance is
    then evaluated about the match the tracker returns (for learned, its sub-pixel refined one)."""
    from dataclasses import replace

    with torch.inference_mode():
        peaks = locate_peaks(samples.response, samples.valid)
    if "tracker_mu" not in samples.meta:
        return peaks
    return replace(peaks, mu=torch.from_numpy(np.asarray(samples.meta["tracker_mu"])).to(peaks.mu.dtype))


def match_errors(samples: Samples, peaks: Peaks) -> np.ndarray:
    """Errors e = (mu - truth) * cell_size (N, 2) px of the located peaks, NaN where the map gave no
    estimate (a NaN cell or no valid cell: the peak value is not finite)."""
    e = (peaks.mu.double().numpy() - samples.truth) * samples.cell_size
    e[~torch.isfinite(peaks.peak).numpy()] = np.nan
    return e


def covariances(model, peaks: Peaks) -> np.ndarray:
    """Sigma (N, 2, 2) px^2 float64 of `model` at the located peaks."""
    with torch.inference_mode():
        return model.covariance_at(peaks).Sigma.double().numpy()


def population_mask(e: np.ndarray, inlier_px: float | None = None) -> np.ndarray:
    """(N,) bool: samples with an estimate and, with inlier_px, an error norm <= inlier_px px."""
    keep = np.isfinite(e).all(1)
    if inlier_px is not None:
        keep &= np.linalg.norm(np.nan_to_num(e, nan=np.inf), axis=1) <= float(inlier_px)
    return keep


def fit_tau(samples: Samples, make_model, *, inlier_px: float | None = None, target: float = 2.0,
            bounds=TAU_BOUNDS, grid_points: int = 16, iterations: int = 14, peaks: Peaks | None = None) -> TauFit:
    """tau with mean NEES = target over the population (see the module docstring).

    make_model(tau) -> CovarianceModel; tau may stand for any parameter Sigma grows with (e.g. the
    structure kind's structure_scale), bounds: its search interval. When no grid interval brackets
    the target, the grid point closest to it (in log NEES) is returned, with bracketed False.
    """
    if len(samples) == 0:
        raise ConfigError("fit_tau: no samples")
    if peaks is None:
        peaks = sample_peaks(samples)
    e = match_errors(samples, peaks)
    keep = population_mask(e, inlier_px)
    if not keep.any():
        raise ConfigError(f"fit_tau: no sample in the population (inlier_px={inlier_px}) out of {len(samples)}")
    e_pop = e[keep]

    def mean_nees(log_tau):
        return float(nees(e_pop, covariances(make_model(float(10.0**log_tau)), peaks)[keep]).mean())

    grid = np.linspace(math.log10(bounds[0]), math.log10(bounds[1]), grid_points)
    values = np.array([mean_nees(g) for g in grid])
    above = values > target
    cross = np.nonzero(above[:-1] & ~above[1:])[0]  # NEES falls through the target as tau grows
    if len(cross):
        lo, hi = grid[cross[0]], grid[cross[0] + 1]
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if mean_nees(mid) > target else (lo, mid)
        best, bracketed = 0.5 * (lo + hi), True
    else:
        best, bracketed = grid[np.argmin(np.abs(np.log(values / target)))], False
        log.warning("mean NEES %.3g..%.3g over tau in [%g, %g] never crosses %g; using the closest grid point",
                    values.min(), values.max(), 10 ** grid[0], 10 ** grid[-1], target)
    tau = float(10.0**best)
    summary = nees_summary(e_pop, covariances(make_model(tau), peaks)[keep])
    return TauFit(tau, summary, bracketed, keep, e)
