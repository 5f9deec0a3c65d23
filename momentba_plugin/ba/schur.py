"""Block normal equations of BA and their solution by the Schur complement on the 3x3 point blocks.

Unknowns: a 6-vector per free camera (left twist, translation first) and a 3-vector per free point.
The system ``[[Hcc, Hcp], [Hcp^T, Hpp]] [dc; dp] = [bc; bp]`` is reduced to the camera system
``S dc = bc - Hcp Hpp^-1 bp`` with ``S = Hcc - Hcp Hpp^-1 Hcp^T``. With ``Hpp = L L^T`` per point
(closed-form batched 3x3 Cholesky), ``G = Hcp L^-T`` is a dense (6F, 3P) matrix and the reduction
is the single BLAS product ``G G^T``; S is factorised by dense Cholesky (scipy).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

#: Marquardt scaling: the damping uses diag(H) clipped to this range (as Ceres does).
DIAG_MIN, DIAG_MAX = 1e-6, 1e32
#: A 3x3 pivot smaller than this fraction of its diagonal entry makes the block singular.
PIVOT_RTOL = 1e-12


class Segments:
    """Sum of per-observation values into ``n`` groups given group ids (sort once + reduceat)."""

    def __init__(self, ids: np.ndarray, n: int):
        self.n = n
        self.order = np.argsort(ids, kind="stable")
        sorted_ids = ids[self.order]
        if sorted_ids.size:
            self.starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]])
            self.present = sorted_ids[self.starts]
        else:
            self.starts = np.zeros(0, dtype=np.int64)
            self.present = np.zeros(0, dtype=np.int64)

    def sum(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros((self.n,) + values.shape[1:])
        if self.starts.size:
            out[self.present] = np.add.reduceat(values[self.order], self.starts, axis=0)
        return out


@dataclass
class Structure:
    """Which observations touch which free unknowns; fixed for one set of active observations.

    ``fc``/``fp`` (O,): free camera / point id of each active observation, -1 when fixed.
    """

    n_cam: int
    n_pt: int
    fc: np.ndarray
    fp: np.ndarray
    cam_seg: Segments
    pt_seg: Segments
    cross: np.ndarray          # observations with both a free camera and a free point
    duplicates: bool           # some (camera, point) pair observed twice

    @classmethod
    def build(cls, fc: np.ndarray, fp: np.ndarray, n_cam: int, n_pt: int) -> "Structure":
        cam_obs = np.flatnonzero(fc >= 0)
        pt_obs = np.flatnonzero(fp >= 0)
        cross = np.flatnonzero((fc >= 0) & (fp >= 0))
        key = fc[cross] * max(n_pt, 1) + fp[cross]
        s = cls(n_cam, n_pt, fc, fp, Segments(fc[cam_obs], n_cam), Segments(fp[pt_obs], n_pt), cross,
                bool(np.unique(key).size < key.size))
        s.cam_obs, s.pt_obs = cam_obs, pt_obs
        return s


@dataclass
class NormalEquations:
    """Assembled blocks: Hcc (F, 6, 6), gc (F, 6), Hpp (P, 3, 3), gp (P, 3), Hcp (B, 6, 3) over
    ``structure.cross``. ``g`` is the gradient of the cost; the LM step solves (H + lam D) d = -g."""

    structure: Structure
    Hcc: np.ndarray
    gc: np.ndarray
    Hpp: np.ndarray
    gp: np.ndarray
    Hcp: np.ndarray


def observation_blocks(Jc: np.ndarray, Jp: np.ndarray, e: np.ndarray):
    """Per-observation Gauss-Newton blocks J^T J and gradients J^T e of (weighted, whitened) rows."""
    JcT = np.swapaxes(Jc, 1, 2)
    JpT = np.swapaxes(Jp, 1, 2)
    return JcT @ Jc, JcT @ Jp, JpT @ Jp, (JcT @ e[:, :, None])[..., 0], (JpT @ e[:, :, None])[..., 0]


def assemble(structure: Structure, Hcc_o, Hcp_o, Hpp_o, gc_o, gp_o) -> NormalEquations:
    """Sum per-observation blocks (arrays over all active observations) into the normal equations."""
    s = structure
    return NormalEquations(s, s.cam_seg.sum(Hcc_o[s.cam_obs]), s.cam_seg.sum(gc_o[s.cam_obs]),
                           s.pt_seg.sum(Hpp_o[s.pt_obs]), s.pt_seg.sum(gp_o[s.pt_obs]), Hcp_o[s.cross])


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


class ReducedSystem:
    """The Schur-reduced camera system of ``H + lam D`` (lam = 0: plain Gauss-Newton), factorised.

    Raises ``np.linalg.LinAlgError`` when S is not positive definite. ``singular_points`` (P,) marks
    point blocks that were not positive definite (their update is held at zero).
    """

    def __init__(self, ne: NormalEquations, lam: float = 0.0):
        s = ne.structure
        F, P = s.n_cam, s.n_pt
        Hpp, Hcc = ne.Hpp.copy(), ne.Hcc.copy()
        if lam > 0:
            Dc, Dp = damping_diagonals(ne)
            idx3, idx6 = np.arange(3), np.arange(6)
            Hpp[:, idx3, idx3] += lam * Dp
            Hcc[:, idx6, idx6] += lam * Dc
        self.Linv, ok = cholesky3_inverse(Hpp)
        self.singular_points = ~ok
        self.F, self.P = F, P
        if F == 0:
            self.G = np.zeros((0, 3 * P))
            self.factor = None
            return
        bc, bp = s.fc[s.cross], s.fp[s.cross]
        G_obs = ne.Hcp @ np.swapaxes(self.Linv[bp], 1, 2)
        G = np.zeros((F, 6, P, 3))
        if s.duplicates:
            np.add.at(G, (bc, slice(None), bp, slice(None)), G_obs)
        else:
            G[bc, :, bp, :] = G_obs
        self.G = G.reshape(6 * F, 3 * P)
        S = -(self.G @ self.G.T)
        blocks = S.reshape(F, 6, F, 6)
        ar = np.arange(F)
        blocks[ar, :, ar, :] += Hcc
        self.S = S
        self.factor = scipy.linalg.cho_factor(S, lower=True, check_finite=False)
        if not np.isfinite(self.factor[0]).all():
            raise np.linalg.LinAlgError("reduced camera system is not positive definite")

    def solve(self, rc: np.ndarray, rp: np.ndarray):
        """Solve for the right-hand sides rc (F, 6), rp (P, 3); returns (dc (F, 6), dp (P, 3))."""
        z = np.einsum("pij,pj->pi", self.Linv, rp)
        if self.F:
            dc = scipy.linalg.cho_solve(self.factor, rc.ravel() - self.G @ z.ravel(), check_finite=False)
            z = z - (self.G.T @ dc).reshape(self.P, 3)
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
