"""Monocular two-view initialisation (ORB-SLAM's): homography and fundamental matrix scored in
parallel, the model chosen by R_H = S_H / (S_H + S_F) > 0.45, the motion recovered from it, points
triangulated with cheirality and Mahalanobis reprojection checks, and the result refused without
enough parallax or when a pure rotation explains nearly all its points. When the model R_H chose cannot be reconstructed, the other is tried (a planar
scene with well calibrated covariances scores R_H just under 0.45, and its degenerate F gives no
valid motion). View 1 is the world frame; the scale is set so the median depth in view 1 is 1.

The rotation test guards the parallax test: the parallax of triangulated points is only as good as
the motion's R. On the still EuRoC clip ORB's matches (exact re-detections at coarse octaves, a
1 px shift at fine ones, 12 % mismatches, sigma^2 up to 28 px^2) gave an essential matrix whose R
was 1 deg off the best pure rotation; the triangulation then turned that error into 1.15 deg of
"parallax". Measured against the best pure rotation, 99 % of those points had not moved.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from momentba_plugin.geometry.lie import make_pose
from momentba_plugin.vo import triangulation as tri
from momentba_plugin.vo.config import InitializerConfig
from momentba_plugin.vo.twoview import fit_models, fit_rotation, pair_information

#: ORB-SLAM keeps a triangulated point only above this parallax (cos 0.99998 ~ 0.36 deg)
MIN_POINT_PARALLAX_COS = 0.99998
#: at least this fraction of a reconstruction's good points must move in a way no pure rotation
#: explains (chi^2 2 dof); still or rotating cameras leave ~1 % (ORB on EuRoC's still clip, 1.3 %),
#: the accepted initialisations on KITTI S1 and TartanAir hospital 16 % or more
MIN_TRANSLATED_FRACTION = 0.1


@dataclass
class Initialization:
    """Outcome of `initialize_two_view`.

    ``T_cw_2``: pose of view 2 (view 1 = identity), translation scaled to median depth 1;
    ``points`` (N, 3) world points per input match (NaN where not ``good``); ``model``
    'homography' or 'essential'; ``ratio_h`` the model-selection ratio; ``parallax_deg`` the
    parallax tested against the threshold; ``reason`` says why it was refused (empty when ok).
    """

    ok: bool
    reason: str = ""
    model: str = ""
    ratio_h: float = float("nan")
    parallax_deg: float = 0.0
    T_cw_2: np.ndarray = field(default_factory=lambda: np.eye(4))
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    good: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


@dataclass
class _Candidate:
    T: np.ndarray
    X: np.ndarray
    good: np.ndarray       # in front of both views, reprojection chi^2 passed (ORB-SLAM's nGood)
    mappable: np.ndarray   # good and parallax above MIN_POINT_PARALLAX_COS
    parallax_deg: float


def _check_motion(R, t, x1, x2, info1, info2, K, sel, cfg: InitializerConfig) -> _Candidate:
    """Triangulate the model's inliers `sel` with view 2 = [R | t] and count ORB-SLAM's good points."""
    n = len(x1)
    T2 = make_pose(R, t)
    X = np.full((n, 3), np.nan)
    X[sel] = tri.triangulate(np.eye(4), T2, x1[sel], x2[sel], K)
    finite = np.all(np.isfinite(X), axis=1)
    Xs = np.where(finite[:, None], X, 0.0)
    chi1, z1 = tri.reprojection_chi2(np.eye(4), Xs, x1, info1, K)
    chi2, z2 = tri.reprojection_chi2(T2, Xs, x2, info2, K)
    cos = tri.parallax_cos(np.zeros(3), tri.camera_centre(T2), Xs)
    good = sel & finite & (z1 > 0) & (z2 > 0) & (chi1 <= cfg.chi2_2dof) & (chi2 <= cfg.chi2_2dof)
    mappable = good & (cos < MIN_POINT_PARALLAX_COS)
    if good.any():
        c = np.sort(cos[good])
        parallax = float(np.degrees(np.arccos(np.clip(c[min(cfg.parallax_rank, len(c) - 1)], -1, 1))))
    else:
        parallax = 0.0
    return _Candidate(T2, X, good, mappable, parallax)


def _homography_motions(H, K):
    Kmat = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    _, Rs, ts, _ = cv2.decomposeHomographyMat(H, Kmat)
    out = []
    for R, t in zip(Rs, ts):
        t = t.ravel()
        nt = np.linalg.norm(t)
        if nt > 1e-9:
            out.append((R, t / nt))
    return out


def _essential_motions(F, K):
    Kmat = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    E = Kmat.T @ F @ Kmat
    R1, R2, t = cv2.decomposeEssentialMat(E)
    t = t.ravel()
    return [(R1, t), (R1, -t), (R2, t), (R2, -t)]


def _select(cands, n_inliers: int, model: str, cfg: InitializerConfig):
    """(best candidate or None, reason) with ORB-SLAM's acceptance rules for each model."""
    if not cands:
        return None, f"{model}: no motion with non-zero translation"
    goods = np.array([c.good.sum() for c in cands])
    order = np.argsort(-goods, kind="stable")
    best = cands[order[0]]
    n_best = int(goods[order[0]])
    n_min = max(cfg.min_good_fraction * n_inliers, cfg.min_triangulated)
    if n_best < n_min:
        return None, f"{model}: {n_best} good points < {n_min:.0f} required"
    if model == "homography":
        second = int(goods[order[1]]) if len(cands) > 1 else 0
        if second >= 0.75 * n_best:
            return None, f"homography: ambiguous motion ({second} vs {n_best} good points)"
    elif (goods > 0.7 * n_best).sum() > 1:
        return None, f"essential: ambiguous motion ({int((goods > 0.7 * n_best).sum())} similar solutions)"
    if best.parallax_deg < cfg.min_parallax_deg:
        return None, f"{model}: parallax {best.parallax_deg:.3f} deg < {cfg.min_parallax_deg} deg"
    return best, ""


def _translation_observed(best: _Candidate, x1, x2, info, K, model: str, cfg: InitializerConfig) -> str:
    """'' when enough of the candidate's good points need its translation, else the refusal reason;
    info (N, 2, 2) is the pair information (px^-2) the models were scored with."""
    g = best.good
    _, explained = fit_rotation(x1[g], x2[g], info[g], K, cfg.chi2_2dof, seed=cfg.ransac_seed)
    translated = 1.0 - explained.mean()
    if translated < MIN_TRANSLATED_FRACTION:
        return (f"{model}: a pure rotation explains {explained.sum()} of {g.sum()} good points "
                f"({translated:.1%} translated < {MIN_TRANSLATED_FRACTION:.0%})")
    return ""


def initialize_two_view(x1, x2, info1, info2, K, cfg: InitializerConfig = InitializerConfig()) -> Initialization:
    """Initialise from N matches: undistorted pixels x1, x2 (N, 2) of views 1 and 2 with their
    information matrices info1, info2 (N, 2, 2) (px^-2); K = (fx, fy, cx, cy)."""
    x1, x2 = np.asarray(x1, np.float64), np.asarray(x2, np.float64)
    n = len(x1)
    if n < max(cfg.min_matches, 8):
        return Initialization(False, f"{n} matches < {max(cfg.min_matches, 8)} required")
    rng = np.random.default_rng(cfg.ransac_seed)
    fit_h, fit_f = fit_models(x1, x2, info1, info2, iterations=cfg.ransac_iterations, rng=rng,
                              chi2_2dof=cfg.chi2_2dof, chi2_1dof=cfg.chi2_1dof)
    total = fit_h.score + fit_f.score
    ratio = fit_h.score / total if total > 0 else 1.0
    info_pair = pair_information(info1, info2)
    fits = {"homography": (fit_h, _homography_motions), "essential": (fit_f, _essential_motions)}
    order = ["homography", "essential"] if ratio > cfg.homography_ratio else ["essential", "homography"]
    reasons, parallaxes = [], []
    for model in order:
        fit, motions = fits[model]
        cands = [_check_motion(R, t, x1, x2, info1, info2, K, fit.inliers, cfg) for R, t in motions(fit.M, K)]
        best, reason = _select(cands, int(fit.inliers.sum()), model, cfg)
        if best is not None:
            reason = _translation_observed(best, x1, x2, info_pair, K, model, cfg)
            if not reason:
                break
            best = None
        reasons.append(reason)
        parallaxes.append(max((c.parallax_deg for c in cands), default=0.0))
    if best is None:
        return Initialization(False, "; ".join(reasons), order[0], ratio, parallaxes[0])
    good = best.mappable
    depth = np.median(best.X[good, 2])
    T2 = best.T.copy()
    T2[:3, 3] /= depth
    X = np.where(good[:, None], best.X / depth, np.nan)
    return Initialization(True, "", model, ratio, best.parallax_deg, T2, X, good)
