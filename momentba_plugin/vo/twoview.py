"""Two-view models for initialisation: batched RANSAC hypotheses of a homography H and a fundamental
matrix F from 8-point minimal sets (ORB-SLAM's scheme), scored with Mahalanobis transfer errors.

x2 ~ H x1 and x2^T F x1 = 0, with x1, x2 (N, 2) undistorted pixels of view 1 and 2. The score of a
model is ORB-SLAM's: sum over matches and directions of (th_score - chi^2) where chi^2 < th; the
chi^2 of a match uses that view's information (Sigma^-1, px^-2): for H the 2-dof transfer error,
for F the 1-dof distance to the epipolar line, whose variance is n^T Sigma n / |n|^2 along the line
normal n. The error of a match carries the noise of both points: with transfer Jacobians close to
the identity (the small baselines of initialisation) its covariance is Sigma_1 + Sigma_2, so both
directions use ``info = (Sigma_1 + Sigma_2)^-1`` (`pair_information`).

The third model, a pure rotation (x2 ~ K R K^-1 x1, R = I for a still camera), is the null
hypothesis of the parallax test: the matches it explains carry no evidence of translation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from momentba_plugin.vo.triangulation import normalised


@dataclass
class ModelFit:
    """Best hypothesis of one model: ``M`` (3, 3), ``score``, ``inliers`` (N,) bool."""

    M: np.ndarray
    score: float
    inliers: np.ndarray


def _hartley(x: np.ndarray):
    """(x normalised (N, 2), T (3, 3)) with zero mean and unit mean absolute deviation (ORB-SLAM)."""
    mean = x.mean(0)
    dev = np.abs(x - mean).mean(0)
    dev = np.where(dev > 1e-12, dev, 1.0)
    T = np.array([[1 / dev[0], 0, -mean[0] / dev[0]], [0, 1 / dev[1], -mean[1] / dev[1]], [0, 0, 1]])
    return (x - mean) / dev, T


def _null_vectors(A: np.ndarray) -> np.ndarray:
    """(S, 9) unit vectors minimising |A v| for each A (S, r, 9): the eigenvector of the smallest
    eigenvalue of A^T A (9x9, cheap for any r; the inputs are Hartley-normalised)."""
    _, V = np.linalg.eigh(A.transpose(0, 2, 1) @ A)
    return V[:, :, 0]


def homography_hypotheses(x1: np.ndarray, x2: np.ndarray, sets: np.ndarray) -> np.ndarray:
    """(S, 3, 3) homographies by normalised DLT from the index sets (S, k), k >= 4."""
    n1, T1 = _hartley(x1)
    n2, T2 = _hartley(x2)
    a, b = n1[sets], n2[sets]  # (S, k, 2)
    u1, v1, u2, v2 = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    z, o = np.zeros_like(u1), np.ones_like(u1)
    r1 = np.stack([z, z, z, -u1, -v1, -o, v2 * u1, v2 * v1, v2], -1)
    r2 = np.stack([u1, v1, o, z, z, z, -u2 * u1, -u2 * v1, -u2], -1)
    A = np.concatenate([r1, r2], axis=1)
    Hn = _null_vectors(A).reshape(-1, 3, 3)
    return np.linalg.inv(T2) @ Hn @ T1


def fundamental_hypotheses(x1: np.ndarray, x2: np.ndarray, sets: np.ndarray) -> np.ndarray:
    """(S, 3, 3) rank-2 fundamental matrices by the normalised 8-point method from sets (S, k), k >= 8."""
    n1, T1 = _hartley(x1)
    n2, T2 = _hartley(x2)
    a, b = n1[sets], n2[sets]
    u1, v1, u2, v2 = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    A = np.stack([u2 * u1, u2 * v1, u2, v2 * u1, v2 * v1, v2, u1, v1, np.ones_like(u1)], -1)
    Fn = _null_vectors(A).reshape(-1, 3, 3)
    U, s, Vt = np.linalg.svd(Fn)
    s[:, 2] = 0.0
    Fn = U @ (s[:, :, None] * Vt)
    return T2.T @ Fn @ T1


def pair_information(info1: np.ndarray, info2: np.ndarray) -> np.ndarray:
    """(N, 2, 2) (Sigma_1 + Sigma_2)^-1 from the two views' information matrices."""
    return np.linalg.inv(np.linalg.inv(info1) + np.linalg.inv(info2))


def quadratic_form(r: np.ndarray, M: np.ndarray) -> np.ndarray:
    """r^T M r for vectors r (..., N, 2) and symmetric 2x2 matrices M (N, 2, 2), written out
    (an einsum of this shape is several times slower)."""
    return (r[..., 0] ** 2 * M[:, 0, 0] + 2.0 * r[..., 0] * r[..., 1] * M[:, 0, 1]
            + r[..., 1] ** 2 * M[:, 1, 1])


def _homogeneous(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones((len(x), 1))], axis=1)


def homography_chi2(H: np.ndarray, x1, x2, info1, info2):
    """Transfer chi^2 (S, N) of x1 -> x2 (info2) and x2 -> x1 (info1) for homographies H (S, 3, 3)."""
    h1, h2 = _homogeneous(x1), _homogeneous(x2)

    def transfer(M, src, dst, info):
        p = (M @ src.T).transpose(0, 2, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = dst[None] - p[..., :2] / p[..., 2:]
            c = quadratic_form(r, info)
        return np.where(np.isfinite(c), c, np.inf)

    with np.errstate(all="ignore"):
        Hinv = np.linalg.pinv(H)
    return transfer(H, h1, x2, info2), transfer(Hinv, h2, x1, info1)


def fundamental_chi2(F: np.ndarray, x1, x2, info1, info2):
    """Epipolar-distance chi^2 (S, N) in view 2 (line F x1, info2) and view 1 (line F^T x2, info1)."""
    h1, h2 = _homogeneous(x1), _homogeneous(x2)

    def line_chi2(lines, pts, info):
        cov = np.linalg.inv(info)
        d = (lines * pts[None]).sum(-1)
        n = lines[..., :2]
        var = quadratic_form(n, cov)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = d * d / var
        return np.where(np.isfinite(c), c, np.inf)

    l2 = (F @ h1.T).transpose(0, 2, 1)
    l1 = (F.transpose(0, 2, 1) @ h2.T).transpose(0, 2, 1)
    return line_chi2(l2, h2, info2), line_chi2(l1, h1, info1)


def score(chi_a: np.ndarray, chi_b: np.ndarray, threshold: float, score_threshold: float):
    """(scores (S,), inliers (S, N)) ORB-SLAM style: a direction adds score_threshold - chi^2 when
    chi^2 < threshold; a match is an inlier when both directions pass."""
    ok_a, ok_b = chi_a < threshold, chi_b < threshold
    s = np.where(ok_a, score_threshold - chi_a, 0.0).sum(-1) + np.where(ok_b, score_threshold - chi_b, 0.0).sum(-1)
    return s, ok_a & ok_b


def minimal_sets(n: int, iterations: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """(iterations, size) index sets, each without repetition."""
    return np.argpartition(rng.random((iterations, n)), size, axis=1)[:, :size]


def _refine(best: ModelFit, hypotheses, chi2_fn, x1, x2, info1, info2, threshold, score_threshold, rounds):
    """Local optimisation of the best hypothesis: refit on all its inliers, keep the refit while it
    scores higher (LO-RANSAC; minimal 8-point sets are noisy)."""
    for _ in range(rounds):
        idx = np.flatnonzero(best.inliers)
        if len(idx) < 8:
            break
        M = hypotheses(x1, x2, idx[None])
        s, inl = score(*chi2_fn(M, x1, x2, info1, info2), threshold, score_threshold)
        if not s[0] > best.score:
            break
        best = ModelFit(M[0], float(s[0]), inl[0])
    return best


def fit_models(x1, x2, info1, info2, *, iterations: int, rng, chi2_2dof: float, chi2_1dof: float,
               refine_rounds: int = 3, max_scored: int = 400):
    """(H fit, F fit): the best of ``iterations`` hypotheses each, from the same 8-point sets, each
    then refit on its inliers. info1, info2: (N, 2, 2) information of each view's points.

    Hypotheses are ranked on at most ``max_scored`` matches drawn at random (the cost is
    iterations x matches); the refit and the final scores use all matches."""
    info1 = info2 = pair_information(info1, info2)
    n = len(x1)
    sets = minimal_sets(n, iterations, 8, rng)
    Hs = homography_hypotheses(x1, x2, sets)
    Fs = fundamental_hypotheses(x1, x2, sets)
    sub = np.sort(rng.choice(n, max_scored, replace=False)) if n > max_scored else np.arange(n)
    a, b, w = x1[sub], x2[sub], info1[sub]
    sH, _ = score(*homography_chi2(Hs, a, b, w, w), chi2_2dof, chi2_2dof)
    # F's 1-dof test, with the 2-dof score threshold so both scores are comparable (ORB-SLAM)
    sF, _ = score(*fundamental_chi2(Fs, a, b, w, w), chi2_1dof, chi2_2dof)
    fits = []
    for M, hyp, chi2_fn, th in ((Hs[int(np.argmax(sH))], homography_hypotheses, homography_chi2, chi2_2dof),
                                (Fs[int(np.argmax(sF))], fundamental_hypotheses, fundamental_chi2, chi2_1dof)):
        s_all, inl = score(*chi2_fn(M[None], x1, x2, info1, info2), th, chi2_2dof)
        fits.append(_refine(ModelFit(M, float(s_all[0]), inl[0]), hyp, chi2_fn, x1, x2, info1, info2, th, chi2_2dof,
                            refine_rounds))
    return fits[0], fits[1]


def _bearings(uv: np.ndarray, K) -> np.ndarray:
    """(N, 3) unit viewing rays in the camera frame of undistorted pixels (N, 2)."""
    b = np.column_stack([normalised(uv, K), np.ones(len(uv))])
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def rotation_chi2(R: np.ndarray, x1, x2, info, K) -> np.ndarray:
    """chi^2 (S, N) of x2 against x1 moved by pure rotations R = R_21 (S, 3, 3) (view 1 -> view 2),
    i.e. transferred by the infinite homography K R K^-1; info (N, 2, 2) px^-2 (`pair_information`)."""
    Kmat = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    p = (Kmat @ R @ np.linalg.inv(Kmat) @ _homogeneous(x1).T).transpose(0, 2, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = quadratic_form(x2[None] - p[..., :2] / p[..., 2:], info)
    return np.where(np.isfinite(c), c, np.inf)


def _kabsch(b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """(S, 3, 3) rotations R minimising sum |b2 - R b1|^2 over each set of rays b1, b2 (S, k, 3)."""
    U, _, Vt = np.linalg.svd(b2.transpose(0, 2, 1) @ b1)
    D = np.ones((len(U), 3))
    D[:, 2] = np.linalg.det(U @ Vt)
    return (U * D[:, None, :]) @ Vt


def fit_rotation(x1, x2, info, K, threshold: float, *, hypotheses: int = 100, rounds: int = 3, seed: int = 0):
    """(R (3, 3), explained (N,) bool): the pure rotation R_21 (no translation: a still or only
    rotating camera) that explains the most matches within chi^2 < threshold, and those matches.
    RANSAC over 2-match minimal sets (Kabsch on the unit rays), the best refit on what it explains."""
    b1, b2 = _bearings(x1, K), _bearings(x2, K)
    sets = minimal_sets(len(x1), hypotheses, 2, np.random.default_rng(seed)) if len(x1) > 2 else np.arange(len(x1))[None]
    Rs = _kabsch(b1[sets], b2[sets])
    counts = (rotation_chi2(Rs, x1, x2, info, K) < threshold).sum(1)
    R = Rs[int(np.argmax(counts))]
    explained = rotation_chi2(R[None], x1, x2, info, K)[0] < threshold
    for _ in range(rounds):
        if explained.sum() < 2:
            break
        R_new = _kabsch(b1[explained][None], b2[explained][None])[0]
        e_new = rotation_chi2(R_new[None], x1, x2, info, K)[0] < threshold
        if e_new.sum() < explained.sum():
            break
        R, explained = R_new, e_new
    return R, explained
