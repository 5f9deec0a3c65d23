"""Block normal equations of BA and their solution by the Schur complement on the 3x3 point blocks.

Unknowns: a 6-vector per free camera (left twist, translation first) and a 3-vector per free point.
The system ``[[Hcc, Hcp], [Hcp^T, Hpp]] [dc; dp] = [bc; bp]`` is reduced to the camera system
``S dc = bc - Hcp Hpp^-1 bp`` with ``S = Hcc - Hcp Hpp^-1 Hcp^T``. With ``Hpp = L L^T`` per point
(closed-form batched 3x3 Cholesky), ``G = Hcp L^-T`` and the reduction is ``S -= G G^T``, done as
one BLAS product per chunk of points (points ordered by first camera, so a chunk's cameras form a
narrow band in a VO window; small problems are a single dense chunk); S is factorised by dense
Cholesky (scipy). Where the compiled core is built (`fastba`, `ba/_fastba.c`), the linearisation
(`lm._State.linearize`: residuals, Jacobians, Huber weights, this module's assembly), the
reduction (S accumulated per point over the pairs of its observations, no dense chunks) and the
sparse products of the solve run in it instead; the numpy code here is its reference and fallback.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from momentba_plugin.ba import fastba

#: Marquardt scaling: the damping uses diag(H) clipped to this range (as Ceres does).
DIAG_MIN, DIAG_MAX = 1e-6, 1e32
#: A 3x3 pivot smaller than this fraction of its diagonal entry makes the block singular.
PIVOT_RTOL = 1e-12


class Segments:
    """Sum per-observation values (observation axis last) into ``n`` groups: sort once + reduceat.

    ``rows``: which observations take part; ``ids``: their group ids.
    """

    def __init__(self, rows: np.ndarray, ids: np.ndarray, n: int):
        self.n = n
        order = np.argsort(ids, kind="stable")
        self.take = rows[order]
        self.identity = bool(self.take.size == rows.size and np.array_equal(self.take, np.arange(rows.size)))
        sorted_ids = ids[order]
        if sorted_ids.size:
            self.starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]])
            self.present = sorted_ids[self.starts]
        else:
            self.starts = np.zeros(0, dtype=np.int64)
            self.present = np.zeros(0, dtype=np.int64)
        self.ends = np.r_[self.starts[1:], self.take.size]

    def gram(self, Jh: np.ndarray, Jg: np.ndarray, e: np.ndarray):
        """Per group ``sum_o Jh^T Jh`` and ``Jg^T e`` by one BLAS product per group (a loop over
        groups, i.e. cameras, never over observations). Jh, Jg (2, d, O), e (2, O)."""
        d = Jh.shape[1]
        H, g = np.zeros((self.n, d, d)), np.zeros((self.n, d))
        take = slice(None) if self.identity else self.take
        Hs, Gs, es = Jh[:, :, take], (Jh if Jg is Jh else Jg)[:, :, take], e[:, take]
        for gid, a, b in zip(self.present, self.starts, self.ends):
            A0, A1 = Hs[0, :, a:b], Hs[1, :, a:b]
            H[gid] = A0 @ A0.T + A1 @ A1.T
            g[gid] = Gs[0, :, a:b] @ es[0, a:b] + Gs[1, :, a:b] @ es[1, a:b]
        return H, g

    def sum(self, values: np.ndarray) -> np.ndarray:
        """values (..., O) -> sums (n, ...)."""
        out = np.zeros((self.n,) + values.shape[:-1])
        if self.starts.size:
            v = values if self.identity else values[..., self.take]
            out[self.present] = np.moveaxis(np.add.reduceat(v, self.starts, axis=-1), -1, 0)
        return out


@dataclass
class Structure:
    """Which observations touch which free unknowns; fixed for one set of active observations.

    ``fc``/``fp`` (O,): free camera / point id of each active observation, -1 when fixed;
    ``cross`` the observations with both a free camera and a free point. The rest is derived on
    first use, by the path that needs it: ``cam_seg`` / ``pt_seg`` (`Segments` per free camera /
    point) and ``duplicates`` (some (camera, point) pair observed twice) for the numpy assembly and
    reduction; ``chunks``, the points split into groups (ordered by their first camera) whose
    cameras span a narrow band, each a `GChunk`, one dense block of G^T (the numpy reduction's);
    ``cross_index``, the cross observations' free cameras and points grouped by point (the compiled
    reduction's, `fastba.CrossIndex`).
    """

    n_cam: int
    n_pt: int
    fc: np.ndarray
    fp: np.ndarray
    cross: np.ndarray

    @classmethod
    def build(cls, fc: np.ndarray, fp: np.ndarray, n_cam: int, n_pt: int) -> "Structure":
        fc, fp = np.ascontiguousarray(fc, np.int64), np.ascontiguousarray(fp, np.int64)
        return cls(n_cam, n_pt, fc, fp, np.flatnonzero((fc >= 0) & (fp >= 0)))

    @functools.cached_property
    def cam_seg(self) -> Segments:
        rows = np.flatnonzero(self.fc >= 0)
        return Segments(rows, self.fc[rows], self.n_cam)

    @functools.cached_property
    def pt_seg(self) -> Segments:
        rows = np.flatnonzero(self.fp >= 0)
        return Segments(rows, self.fp[rows], self.n_pt)

    @functools.cached_property
    def duplicates(self) -> bool:
        key = self.fc[self.cross] * max(self.n_pt, 1) + self.fp[self.cross]
        return bool(np.unique(key).size < key.size)

    @functools.cached_property
    def chunks(self) -> list:
        return GChunk.split(self.fc[self.cross], self.fp[self.cross], self.n_pt)

    @functools.cached_property
    def cross_index(self) -> fastba.CrossIndex:
        bc, bp = self.fc[self.cross], self.fp[self.cross]
        by_point = np.argsort(bp, kind="stable")
        sorted_pt = bp[by_point]
        starts = np.r_[np.flatnonzero(np.r_[True, sorted_pt[1:] != sorted_pt[:-1]]) if bp.size else [], bp.size]
        return fastba.CrossIndex(bc, bp, by_point, starts)


#: Target number of G^T rows (3 per point) in one chunk: big enough for BLAS, small enough that the
#: cameras of a chunk form a narrow band in a VO window.
CHUNK_ROWS = 1536


@dataclass
class GChunk:
    """One dense block of G^T (3 n_points, 6 n_cams): points ``points`` (free ids), cameras
    ``c0 .. c0 + n_cams - 1``; ``obs`` indexes the cross observations it holds and ``index``
    (3, 6, len(obs)) their flat positions in the block."""

    points: np.ndarray
    c0: int
    n_cams: int
    obs: np.ndarray
    index: np.ndarray

    @staticmethod
    def split(bc: np.ndarray, bp: np.ndarray, n_pt: int) -> list:
        """Chunks of points sorted by their first observing camera (a loop over chunks only)."""
        if bc.size == 0:
            return []
        first = np.full(n_pt, np.iinfo(np.int64).max)
        np.minimum.at(first, bp, bc)
        seen = np.flatnonzero(first < np.iinfo(np.int64).max)
        order = seen[np.argsort(first[seen], kind="stable")]
        rank = np.empty(n_pt, dtype=np.int64)
        rank[order] = np.arange(order.size)
        per = max(CHUNK_ROWS // 3, 1)
        obs_chunk = rank[bp] // per
        by_chunk = np.argsort(obs_chunk, kind="stable")
        bounds = np.searchsorted(obs_chunk[by_chunk], np.arange(0, order.size // per + 2))
        chunks = []
        for k in range(len(bounds) - 1):
            obs = by_chunk[bounds[k]:bounds[k + 1]]
            if obs.size == 0:
                continue
            pts = order[k * per:(k + 1) * per]
            c0, c1 = int(bc[obs].min()), int(bc[obs].max())
            local_p = rank[bp[obs]] - k * per
            rows = 3 * local_p[None, None, :] + np.arange(3)[:, None, None]
            cols = 6 * (bc[obs] - c0)[None, None, :] + np.arange(6)[None, :, None]
            chunks.append(GChunk(pts, c0, c1 - c0 + 1, obs, rows * (6 * (c1 - c0 + 1)) + cols))
        return chunks


@dataclass
class NormalEquations:
    """Assembled blocks: Hcc (F, 6, 6), gc (F, 6), Hpp (P, 3, 3), gp (P, 3), and the per-observation
    cross blocks Hcp (6, 3, B) over ``structure.cross``. ``g`` is the gradient of the cost; the LM
    step solves (H + lam D) d = -g."""

    structure: Structure
    Hcc: np.ndarray
    gc: np.ndarray
    Hpp: np.ndarray
    gp: np.ndarray
    Hcp: np.ndarray


def _outer_sum(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """sum_k A[k, :, None] B[k, None, :] over the residual rows k; (2, a, O), (2, b, O) -> (a, b, O)."""
    return A[0, :, None] * B[0, None] + A[1, :, None] * B[1, None]


def _outer_self(A: np.ndarray) -> np.ndarray:
    """`_outer_sum(A, A)`, (2, a, O) -> (a, a, O): the upper triangle computed, the lower mirrored
    (the same numbers: products commute)."""
    a = A.shape[1]
    out = np.empty((a, a, A.shape[2]))
    for i in range(a):  # a loop over the a <= 6 rows, not over observations
        out[i, i:] = A[0, i] * A[0, i:] + A[1, i] * A[1, i:]
        out[i + 1:, i] = out[i, i + 1:]
    return out


def assemble_gauss_newton(structure: Structure, Jc: np.ndarray, Jp: np.ndarray, e: np.ndarray,
                          Jc_h: np.ndarray | None = None, Jp_h: np.ndarray | None = None) -> NormalEquations:
    """Normal equations from whitened, weighted Jacobians (observation axis last): gradient J^T e,
    Hessian Jh^T Jh with ``Jh`` = (Jc_h, Jp_h) when given (robust-kernel corrected rows), else J."""
    s = structure
    Jc_h = Jc if Jc_h is None else Jc_h
    Jp_h = Jp if Jp_h is None else Jp_h
    Hcc, gc = s.cam_seg.gram(Jc_h, Jc, e)
    return NormalEquations(s, Hcc, gc, s.pt_seg.sum(_outer_self(Jp_h)), s.pt_seg.sum(Jp[0] * e[0] + Jp[1] * e[1]),
                           _outer_sum(Jc_h[..., s.cross], Jp_h[..., s.cross]))


def assemble(structure: Structure, Hcc_o, Hcp_o, Hpp_o, gc_o, gp_o) -> NormalEquations:
    """Sum per-observation blocks (observation axis last, all active observations) into the system."""
    s = structure
    return NormalEquations(s, s.cam_seg.sum(Hcc_o), s.cam_seg.sum(gc_o), s.pt_seg.sum(Hpp_o), s.pt_seg.sum(gp_o),
                           Hcp_o[..., s.cross])


def cholesky3_inverse(H: np.ndarray):
    """Inverse lower Cholesky factor ``L^-1`` of each SPD 3x3 block (closed form), and an ok mask.

    Blocks that are not numerically positive definite get ``L^-1 = 0`` (ok False).
    """
    a00, a10, a11 = H[:, 0, 0], H[:, 1, 0], H[:, 1, 1]
    a20, a21, a22 = H[:, 2, 0], H[:, 2, 1], H[:, 2, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = a00 > 0
        l00 = np.sqrt(np.where(ok, a00, 1.0))
        l10, l20 = a10 / l00, a20 / l00
        d1 = a11 - l10 * l10
        ok &= d1 > PIVOT_RTOL * np.abs(a11)
        l11 = np.sqrt(np.where(ok, d1, 1.0))
        l21 = (a21 - l20 * l10) / l11
        d2 = a22 - l20 * l20 - l21 * l21
        ok &= d2 > PIVOT_RTOL * np.abs(a22)
        l22 = np.sqrt(np.where(ok, d2, 1.0))
    M = np.zeros_like(H)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 * m11
    M[:, 0, 0], M[:, 1, 1], M[:, 2, 2] = m00, m11, m22
    M[:, 1, 0] = m10
    M[:, 2, 1] = -l21 * m11 * m22
    M[:, 2, 0] = -(l20 * m00 + l21 * m10) * m22
    M[~ok] = 0.0
    return M, ok


def damping_diagonals(ne: NormalEquations):
    """Marquardt scaling diagonals (F, 6) and (P, 3)."""
    Dc = np.clip(np.diagonal(ne.Hcc, axis1=1, axis2=2), DIAG_MIN, DIAG_MAX)
    Dp = np.clip(np.diagonal(ne.Hpp, axis1=1, axis2=2), DIAG_MIN, DIAG_MAX)
    return Dc, Dp


def truncated_point_factors(Hpp: np.ndarray, rtol: float):
    """Factors ``M`` (P, 3, 3) with ``M^T M = Q_s Lambda_s^-1 Q_s^T``, the inverse of each 3x3 point
    block restricted to its strong eigen-directions (eigenvalue > rtol * largest eigenvalue); the
    other directions are held fixed (their rows of M are zero). Also the number of held directions
    (P,) and the eigenvalues (P, 3), ascending. Solving with M in place of the Cholesky factor is
    Gauss-Newton on the subspace ``dp in span(Q_s)``, the exact solution of that restricted system."""
    w, Q = np.linalg.eigh(Hpp)
    top = w[:, -1:]
    strong = (w > rtol * top) & (top > 0)
    scale = np.where(strong, 1.0 / np.sqrt(np.where(strong, w, 1.0)), 0.0)
    M = np.swapaxes(Q, 1, 2) * scale[:, :, None]          # rows: scaled eigenvectors
    return M, 3 - strong.sum(1), w


class ReducedSystem:
    """The Schur-reduced camera system of ``H + lam D`` (lam = 0: plain Gauss-Newton), factorised.

    Raises ``np.linalg.LinAlgError`` when S is not positive definite. ``singular_points`` (P,) marks
    point blocks that were not positive definite (their update is held at zero).
    ``point_factors``: optional (P, 3, 3) factors M with ``M^T M`` in place of each Hpp^-1 (e.g.
    `truncated_point_factors`); lam must then be 0 and no point block counts as singular.
    The reduction runs in the compiled core when `fastba.available`, else in numpy (`_reduce_numpy`).
    """

    def __init__(self, ne: NormalEquations, lam: float = 0.0, point_factors: np.ndarray | None = None):
        s = ne.structure
        F, P = s.n_cam, s.n_pt
        Hpp, Hcc = ne.Hpp.copy(), ne.Hcc.copy()
        if lam > 0:
            if point_factors is not None:
                raise ValueError("point_factors are for the undamped system (lam = 0)")
            Dc, Dp = damping_diagonals(ne)
            idx3, idx6 = np.arange(3), np.arange(6)
            Hpp[:, idx3, idx3] += lam * Dp
            Hcc[:, idx6, idx6] += lam * Dc
        self.structure = s
        self.compiled = fastba.available()
        if self.compiled:
            S, self.Linv, ok, self._Gt = fastba.reduce(s.cross_index, Hcc, Hpp, ne.Hcp, point_factors)
        elif point_factors is None:
            self.Linv, ok = cholesky3_inverse(Hpp)
        else:
            self.Linv, ok = point_factors, np.ones(P, dtype=bool)
        self.singular_points = ~ok
        self.F, self.P = F, P
        self.blocks = []
        if F == 0:
            self.factor = None
            return
        if not self.compiled:
            S = self._reduce_numpy(ne, Hcc, triangular=point_factors is None)
        self.S = S
        self.factor = scipy.linalg.cho_factor(S, lower=True, check_finite=False)
        if not np.isfinite(self.factor[0]).all():
            raise np.linalg.LinAlgError("reduced camera system is not positive definite")

    def _reduce_numpy(self, ne: NormalEquations, Hcc: np.ndarray, triangular: bool) -> np.ndarray:
        """S = Hcc - G G^T by one dense product per chunk of points (kept in ``blocks`` for `solve`)."""
        s, F = ne.structure, self.F
        Lb = np.ascontiguousarray(self.Linv[s.fp[s.cross]].transpose(1, 2, 0))  # (3, 3, B): Lb[b, m]
        Hcp = ne.Hcp
        # G^T blocks L^-1 Hcp^T, (3, 6, B); L^-1 is lower triangular, so row i sums over k <= i only
        if triangular:
            Gt_obs = np.empty((3,) + Hcp.shape[:1] + Hcp.shape[2:])
            Gt_obs[0] = Lb[0, 0] * Hcp[:, 0]
            Gt_obs[1] = Lb[1, 0] * Hcp[:, 0] + Lb[1, 1] * Hcp[:, 1]
            Gt_obs[2] = Lb[2, 0] * Hcp[:, 0] + Lb[2, 1] * Hcp[:, 1] + Lb[2, 2] * Hcp[:, 2]
        else:
            Gt_obs = np.einsum("ikb,jkb->ijb", Lb, Hcp)
        S = np.zeros((6 * F, 6 * F))
        for ch in s.chunks:              # S -= G G^T, one BLAS product per chunk (camera band)
            Gc = np.zeros(18 * len(ch.points) * ch.n_cams)
            if s.duplicates:
                np.add.at(Gc, ch.index, Gt_obs[..., ch.obs])
            else:
                Gc[ch.index] = Gt_obs[..., ch.obs]
            Gc = Gc.reshape(3 * len(ch.points), 6 * ch.n_cams)
            band = slice(6 * ch.c0, 6 * (ch.c0 + ch.n_cams))
            S[band, band] -= Gc.T @ Gc
            self.blocks.append((ch, band, Gc))
        blocks = S.reshape(F, 6, F, 6)
        ar = np.arange(F)
        blocks[ar, :, ar, :] += Hcc
        return S

    def solve(self, rc: np.ndarray, rp: np.ndarray):
        """Solve for the right-hand sides rc (F, 6), rp (P, 3); returns (dc (F, 6), dp (P, 3))."""
        z = np.ascontiguousarray(np.einsum("pij,pj->pi", self.Linv, rp), np.float64)
        if self.F:
            s = self.structure
            rhs = np.array(rc, np.float64).ravel()
            if self.compiled:
                fastba.reduce_rhs(s.cross_index, self._Gt, z, rhs)
            for ch, band, Gc in self.blocks:
                rhs[band] -= Gc.T @ z[ch.points].ravel()
            dc = scipy.linalg.cho_solve(self.factor, rhs, check_finite=False)
            if self.compiled:
                fastba.back_substitute(s.cross_index, self._Gt, dc, z)
            for ch, band, Gc in self.blocks:
                z[ch.points] -= (Gc @ dc[band]).reshape(-1, 3)
            dc = dc.reshape(self.F, 6)
        else:
            dc = np.zeros((0, 6))
        dp = np.einsum("pji,pj->pi", self.Linv, z)
        return dc, dp

    def camera_covariances(self) -> np.ndarray:
        """Diagonal 6x6 blocks of the camera part of H^-1 (= S^-1), (F, 6, 6)."""
        if not self.F:
            return np.zeros((0, 6, 6))
        Sinv = scipy.linalg.cho_solve(self.factor, np.eye(6 * self.F), check_finite=False)
        ar = np.arange(self.F)
        return Sinv.reshape(self.F, 6, self.F, 6)[ar, :, ar, :]

    def condition_estimate(self) -> float:
        """Ratio of the largest to the smallest eigenvalue of S (inf when S is absent)."""
        if not self.F:
            return 1.0
        w = np.linalg.eigvalsh(self.S)
        return float(w[-1] / w[0]) if w[0] > 0 else np.inf
