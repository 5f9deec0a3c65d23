"""From tracker output (distorted pixels, covariance in distorted px²) to BA measurements:
undistorted pixels, Sigma_u = J Sigma_d J^T with J = d(undistorted)/d(distorted), W = Sigma_u^-1;
and the calibration of moment covariances to the errors they predict (`calibrated_covariance`,
fitted with `fit_calibration` on matches with ground truth).
"""
from __future__ import annotations

import numpy as np

from momentba_plugin.covariance.nees import nees
from momentba_plugin.errors import SolverError

#: covariances with an eigenvalue below this (px²) are treated as unusable
MIN_EIGENVALUE = 1e-6


def to_undistorted(camera, uv_d: np.ndarray, cov_d: np.ndarray):
    """(uv (N, 2), cov (N, 2, 2), info (N, 2, 2), ok (N,)) for distorted pixels uv_d (N, 2) with
    covariances cov_d (N, 2, 2) px² of the distorted image. Rows with ok False (undistortion did not
    converge, non-finite or not positive-definite covariance) hold identity covariances and must not
    be used."""
    uv_d = np.asarray(uv_d, np.float64)
    cov_d = np.asarray(cov_d, np.float64)
    n = len(uv_d)
    eye = np.broadcast_to(np.eye(2), (n, 2, 2))
    if n == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), np.zeros(0, bool)
    if camera.is_distorted:
        uv, ok = camera.undistort_points(uv_d, return_mask=True)
        J = np.array(eye)
        if ok.any():
            J[ok] = camera.undistortion_jacobian(uv_d[ok])
        cov = J @ cov_d @ J.transpose(0, 2, 1)
    else:
        uv, ok, cov = uv_d.copy(), np.ones(n, bool), cov_d.copy()
    cov = 0.5 * (cov + cov.transpose(0, 2, 1))
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    lam_min = 0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b)
    ok &= np.isfinite(cov).all(axis=(1, 2)) & np.isfinite(uv).all(axis=1) & (lam_min > MIN_EIGENVALUE)
    cov = np.where(ok[:, None, None], cov, eye)
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
    info = np.stack([np.stack([cov[:, 1, 1], -cov[:, 0, 1]], -1), np.stack([-cov[:, 1, 0], cov[:, 0, 0]], -1)], 1)
    info = info / det[:, None, None]
    return np.where(ok[:, None], uv, 0.0), cov, info, ok


def isotropic_part(cov: np.ndarray) -> np.ndarray:
    """tr(C)/2 * I of covariances (N, 2, 2) px²: the same size (mean variance), no direction."""
    c = np.asarray(cov, np.float64)
    return 0.5 * (c[:, 0, 0] + c[:, 1, 1])[:, None, None] * np.eye(2)


def floored_information(cov: np.ndarray, min_variance_px2: float) -> np.ndarray:
    """Information (N, 2, 2) px^-2 of covariances (N, 2, 2) px² with min_variance_px2 * I added: a
    floor for gates that a tracker's over-confident sub-pixel covariances would make too strict."""
    c = np.asarray(cov, np.float64) + min_variance_px2 * np.eye(2)
    det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] * c[:, 1, 0]
    info = np.stack([np.stack([c[:, 1, 1], -c[:, 0, 1]], -1), np.stack([-c[:, 1, 0], c[:, 0, 0]], -1)], 1)
    return info / det[:, None, None]


def covariance_summary(cov: np.ndarray) -> dict:
    """Statistics of covariances (N, 2, 2) px²: trace and anisotropy (sqrt(lambda_max / lambda_min))."""
    if len(cov) == 0:
        return {"count": 0}
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    half = np.sqrt(0.25 * (a - d) ** 2 + b * b)
    lmax, lmin = 0.5 * (a + d) + half, np.maximum(0.5 * (a + d) - half, 1e-12)
    tr, an = a + d, np.sqrt(lmax / lmin)
    return {"count": int(len(cov)), "trace_mean": float(tr.mean()), "trace_median": float(np.median(tr)),
            "anisotropy_mean": float(an.mean()), "anisotropy_median": float(np.median(an))}


def calibrated_covariance(cov: np.ndarray, magnitude_exponent: float, anisotropy_exponent: float,
                          reference_px2: float) -> np.ndarray:
    """Moment covariances (N, 2, 2) px² mapped to the error they predict in the VO, keeping their axes.

    With eigenvalues l1 <= l2, the size g = sqrt(l1 l2) (px², geometric-mean variance) becomes
    ``(g / reference_px2) ** magnitude_exponent`` px² (a match of size reference_px2 gets 1 px², the
    constant mode's weight) and the axis ratio r = sqrt(l2 / l1) becomes ``r ** anisotropy_exponent``.
    Exponents 1, 1 and reference 1 px² return the input. Measured on synthetic VO runs, a match's
    error grows much more slowly than the moments' size and less than their axis ratio
    (eval/vo_diagnostics.py)."""
    cov = np.asarray(cov, np.float64)
    if len(cov) == 0:
        return cov.copy()
    w, V = np.linalg.eigh(0.5 * (cov + cov.transpose(0, 2, 1)))
    w = np.maximum(w, MIN_EIGENVALUE)
    size = (np.sqrt(w[:, 0] * w[:, 1]) / reference_px2) ** magnitude_exponent
    ratio = np.sqrt(w[:, 1] / w[:, 0]) ** anisotropy_exponent
    lam = np.stack([size / ratio, size * ratio], axis=1)
    return (V * lam[:, None, :]) @ V.transpose(0, 2, 1)


def fit_calibration(err: np.ndarray, cov: np.ndarray, bins: int = 4) -> tuple:
    """(magnitude_exponent, anisotropy_exponent, reference_px2) of `calibrated_covariance` for
    matches err (N, 2) px with moment covariances cov (N, 2, 2): the exponents make the median NEES
    equal across size x axis-ratio bins (grid search, least squares on log medians), and the reference is
    the median size sqrt(l1 l2) (px²) of the matches, so that an ordinary match weighs as much as with
    constant 1 px² weights and the chi² gates keep their meaning (the renderer's absolute error
    scale does not carry over to real images)."""
    w = np.linalg.eigvalsh(cov)
    size, ratio = np.sqrt(w[:, 0] * w[:, 1]), np.sqrt(w[:, 1] / np.maximum(w[:, 0], 1e-12))
    cell = (np.digitize(size, np.quantile(size, np.linspace(0, 1, bins + 1)[1:-1])) * bins
            + np.digitize(ratio, np.quantile(ratio, np.linspace(0, 1, bins + 1)[1:-1])))
    cells = [c for c in np.unique(cell) if (cell == c).sum() >= 50]
    if len(cells) < 2:
        raise SolverError(f"fit_calibration: {len(err)} matches fill {len(cells)} size x axis-ratio bins with at "
                          "least 50 matches; at least 2 such bins are needed")
    best = None
    for a in np.linspace(0.0, 1.0, 21):
        for b in np.linspace(0.0, 1.0, 21):
            q = nees(err, calibrated_covariance(cov, a, b, 1.0))
            logs = np.log([np.median(q[cell == c]) for c in cells])
            loss = float(((logs - logs.mean()) ** 2).sum())
            if best is None or loss < best[0]:
                best = (loss, a, b)
    _, a, b = best
    return float(a), float(b), float(np.median(size))
