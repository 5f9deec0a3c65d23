"""Optional compiled core of the BA's normal equations and Schur reduction: `_fastba.c`, via ctypes.

`linearize`, `squared_errors`, `reduce` and `reduce_rhs` / `back_substitute` compute what
`lm._State.linearize` (residuals, Jacobians, Huber weights, `schur.assemble_gauss_newton`),
`lm._State.evaluate`'s residuals, `schur.ReducedSystem` and its `solve` compute with numpy
(gathers, reductions, one dense product per chunk of points), in loops over observations and
points; `pose_lm` runs the LM iterations of `pose_only._lm` (a pose against fixed points) whole, so
a tracked frame's pose-only step makes four calls instead of a few hundred numpy ones. The numpy
code stays the reference and the fallback: `available` says when the kernel runs (built,
loadable, and MOMENTBA_NO_FASTPATH unset). One float64 build, no instruction-set instances (no
MOMENTBA_FASTPATH_ISA): the same code runs on every x86-64 CPU. Results differ from numpy's by the
order of the sums only (~1e-15 relative per linearisation; pose-only solutions, where a stopping
test sees those last digits, within ~1e-9).
"""
from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import numpy as np

from momentba_plugin import native
from momentba_plugin.errors import SolverError
from momentba_plugin.geometry import lie

_LIB_NAME = "_fastba"
#: MBA_ABI of the _fastba.c this module was written for
_ABI = 3
#: se3_exp's Taylor coefficients for mba_pose_lm (3, 5): geometry.lie's, the one source of them
_SE3_SERIES = np.ascontiguousarray([lie.SERIES_A, lie.SERIES_B, lie.SERIES_C], np.float64)


@functools.cache
def _library():
    """The loaded ctypes library (loaded once), or None when it is absent or broken."""
    lib = native.load_library(Path(__file__).resolve().parent, _LIB_NAME, "BA fast path", "numpy", "mba_abi", _ABI)
    if lib is None:
        return None
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.mba_linearize.argtypes = [i64] * 6 + [ptr] * 9 + [ctypes.c_double, ctypes.c_int] + [ptr] * 7
    lib.mba_squared_errors.argtypes = [i64] * 3 + [ptr] * 9
    lib.mba_reduce.argtypes = [i64, i64, i64, ptr, ptr, ptr, ptr, i64] + [ptr] * 8
    lib.mba_reduce_rhs.argtypes = lib.mba_back_substitute.argtypes = [i64, i64, i64] + [ptr] * 5
    dbl = ctypes.c_double
    lib.mba_pose_lm.argtypes = [i64] + [ptr] * 8 + [dbl, i64, dbl, ptr, dbl] + [ptr] * 3
    for fn in (lib.mba_linearize, lib.mba_squared_errors, lib.mba_reduce, lib.mba_reduce_rhs, lib.mba_back_substitute,
               lib.mba_pose_lm):
        fn.restype = ctypes.c_int
    return lib


def available() -> bool:
    """True when the compiled kernel runs (built and loadable, MOMENTBA_NO_FASTPATH not 1)."""
    return not native.disabled() and _library() is not None


def _ptr(a: np.ndarray | None):
    return None if a is None else a.ctypes.data


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.float64)


def _call(name: str, *args) -> None:
    if getattr(_library(), name)(*args):
        raise SolverError(f"BA fast path: {name} found an observation id out of range (inconsistent structure)")


class Observations:
    """The arrays of one problem's observations that stay fixed while its estimate changes, made
    contiguous and their addresses taken once (an address costs about 1.5 us; an LM iteration passes
    dozens): pose / point indices cam, pt (O,), free camera / point ids fc, fp (O,) (-1: fixed) of
    n_cam free cameras and n_pt free points, n_cross observations with both (`schur.Structure`'s),
    pixels uv_t (2, O), whitening rows U_t (3, O), K = (fx, fy, cx, cy)."""

    def __init__(self, cam, pt, fc, fp, n_cam: int, n_pt: int, n_cross: int, uv_t, U_t, K):
        self._arrays = tuple(np.ascontiguousarray(a, np.int64) for a in (cam, pt, fc, fp)) + tuple(
            _f64(a) for a in (uv_t, U_t, K))
        self.n_obs, self.n_cam, self.n_pt, self.n_cross = len(cam), int(n_cam), int(n_pt), int(n_cross)
        self.cam, self.pt, self.fc, self.fp, self.uv, self.U, self.K = (a.ctypes.data for a in self._arrays)


class CrossIndex:
    """The cross observations of one `schur.Structure` (a free camera and a free point) for the
    reduction, their addresses taken once: camera / point ids bc, bp (B,), and ``by_point`` (B,)
    grouping them by point, group g = by_point[point_starts[g]:point_starts[g + 1]]."""

    def __init__(self, bc, bp, by_point, point_starts):
        self._arrays = tuple(np.ascontiguousarray(a, np.int64) for a in (bc, bp, by_point, point_starts))
        self.n_cross, self.n_groups = len(bc), len(point_starts) - 1
        self.bc, self.bp, self.by_point, self.starts = (a.ctypes.data for a in self._arrays)


def linearize(obs: Observations, T: np.ndarray, X: np.ndarray, huber_k: float, exact: bool):
    """((Hcc (F, 6, 6), gc (F, 6), Hpp (P, 3, 3), gp (P, 3), Hcp (6, 3, B)), s (O,), depth (O,)):
    the normal equations of `lm._State.linearize` at poses T (M, 4, 4) T_cw and world points X
    (Pw, 3) for the observations ``obs`` (Huber threshold huber_k on |e|, inf: plain least squares;
    ``exact``: the exact Huber Hessian's projection, else IRLS), and on the way what
    `squared_errors` gives at the same estimate."""
    T, X = _f64(T), _f64(X)
    Hcc, gc = np.empty((obs.n_cam, 6, 6)), np.empty((obs.n_cam, 6))
    Hpp, gp = np.empty((obs.n_pt, 3, 3)), np.empty((obs.n_pt, 3))
    Hcp = np.empty((6, 3, obs.n_cross))
    s, depth = np.empty(obs.n_obs), np.empty(obs.n_obs)
    _call("mba_linearize", obs.n_obs, len(T), len(X), obs.n_cam, obs.n_pt, obs.n_cross, obs.cam, obs.pt, obs.fc,
          obs.fp, _ptr(T), _ptr(X), obs.uv, obs.U, obs.K, float(huber_k), int(bool(exact)), _ptr(Hcc), _ptr(gc),
          _ptr(Hpp), _ptr(gp), _ptr(Hcp), _ptr(s), _ptr(depth))
    return (Hcc, gc, Hpp, gp, Hcp), s, depth


def squared_errors(obs: Observations, T: np.ndarray, X: np.ndarray):
    """(s (O,) = |e|^2 of the whitened residuals, depth (O,) m: the camera-frame z) per observation of
    ``obs`` at (T, X), as `lm._State.evaluate` computes them."""
    T, X = _f64(T), _f64(X)
    s, depth = np.empty(obs.n_obs), np.empty(obs.n_obs)
    _call("mba_squared_errors", obs.n_obs, len(T), len(X), obs.cam, obs.pt, _ptr(T), _ptr(X), obs.uv, obs.U, obs.K,
          _ptr(s), _ptr(depth))
    return s, depth


def reduce(index: CrossIndex, Hcc, Hpp, Hcp, factors=None):
    """(S (6F, 6F), M (P, 3, 3), ok (P,) bool, Gt (B, 3, 6)) of `schur.ReducedSystem`: the reduced
    camera matrix ``Hcc - sum G G^T`` with ``G^T = M Hcp^T`` per cross observation of ``index``, M
    the inverse Cholesky factor of each (damped) point block Hpp (zero and ok False where not
    positive definite) or the given ``factors`` (P, 3, 3)."""
    Hcc, Hpp, Hcp = _f64(Hcc), _f64(Hpp), _f64(Hcp)
    F, P, B = len(Hcc), len(Hpp), index.n_cross
    factors = None if factors is None else _f64(factors)
    S, M = np.empty((6 * F, 6 * F)), np.empty((P, 3, 3))
    ok, Gt = np.empty(P, np.uint8), np.empty((B, 3, 6))
    _call("mba_reduce", F, P, B, index.bc, index.bp, index.by_point, index.starts, index.n_groups, _ptr(Hcc), _ptr(Hpp),
          _ptr(Hcp), _ptr(factors), _ptr(M), _ptr(ok), _ptr(Gt), _ptr(S))
    return S, M, ok.astype(bool), Gt


def reduce_rhs(index: CrossIndex, Gt: np.ndarray, z: np.ndarray, rhs: np.ndarray) -> None:
    """rhs (6F,) float64 -= G z in place (ReducedSystem.solve's reduced right-hand side); z (P, 3)."""
    z = _f64(z)
    _call("mba_reduce_rhs", rhs.size // 6, len(z), index.n_cross, index.bc, index.bp, _ptr(Gt), _ptr(z), _ptr(rhs))


def back_substitute(index: CrossIndex, Gt: np.ndarray, dc: np.ndarray, z: np.ndarray) -> None:
    """z (P, 3) float64, C-contiguous -= G^T dc in place (ReducedSystem.solve's back substitution);
    dc (6F,)."""
    dc = _f64(dc)
    _call("mba_back_substitute", dc.size // 6, len(z), index.n_cross, index.bc, index.bp, _ptr(Gt), _ptr(dc), _ptr(z))


def pose_lm(obs: Observations, Xw: np.ndarray, T: np.ndarray, huber_k: float, iters: int, min_depth: float):
    """(T (4, 4) T_cw, iterations done) of `pose_only._lm` from the pose T against the fixed world
    points Xw (O, 3) of ``obs`` (one free camera, every point fixed; Huber threshold huber_k, inf:
    plain least squares; a step is kept only with every depth above min_depth m). The same schedule
    and arithmetic as the numpy loop, up to the order of the sums (LU with partial pivoting for
    the 6x6 step, as numpy.linalg.solve)."""
    T, Xw = np.array(T, np.float64, order="C"), _f64(Xw)
    s, depth = np.empty(obs.n_obs), np.empty(obs.n_obs)
    it = _library().mba_pose_lm(obs.n_obs, obs.cam, obs.pt, obs.fc, obs.fp, _ptr(Xw), obs.uv, obs.U, obs.K,
                                float(huber_k), int(iters), float(min_depth), _ptr(_SE3_SERIES),
                                float(lie.SMALL_ANGLE_FLOAT64), _ptr(T), _ptr(s), _ptr(depth))
    if it < 0:
        raise SolverError("BA fast path: mba_pose_lm found an observation id out of range (inconsistent structure)")
    return T, int(it)
