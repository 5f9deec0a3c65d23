"""Normalised estimation error squared of matches against ground truth (numpy, float64): how well
a covariance describes the error. For a calibrated 2-D covariance eᵀΣ⁻¹e follows chi² with 2
dof: mean 2, and 95 % of the matches inside the 5.991 ellipse."""
from __future__ import annotations

import numpy as np

CHI2_2_95 = 5.991  #: 95 % quantile of chi² with 2 dof


def nees(e: np.ndarray, Sigma: np.ndarray) -> np.ndarray:
    """eᵀ Σ⁻¹ e (N,) for errors e (N, 2) px and covariances Sigma (N, 2, 2) px² (closed-form 2x2 inverse)."""
    a, b, c = Sigma[:, 0, 0], Sigma[:, 0, 1], Sigma[:, 1, 1]
    det = a * c - b * b
    return (c * e[:, 0] ** 2 - 2 * b * e[:, 0] * e[:, 1] + a * e[:, 1] ** 2) / det


def nees_summary(e: np.ndarray, Sigma: np.ndarray) -> dict:
    """Mean and median NEES, fraction inside the 95 % ellipse, and the count."""
    q = nees(e, Sigma)
    return {"nees_mean": float(q.mean()), "nees_median": float(np.median(q)),
            "fraction_in_95": float((q <= CHI2_2_95).mean()), "n": int(len(q))}
