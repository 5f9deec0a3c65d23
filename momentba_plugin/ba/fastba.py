"""Optional compiled core of the BA's normal equations and Schur reduction: `_fastba.c`, via ctypes.

`linearize`, `squared_errors`, `reduce` and `reduce_rhs` / `back_substitute` compute what
`lm._State.linearize` (residuals, Jacobians, Huber weights, `schur.assemble_gauss_newton`),
`lm._State.evaluate`'s residuals, `schur.ReducedSystem` and its
`solve` compute with numpy (gathers, reductions, one dense product per chunk of points), in loops
over observations and points. The
numpy code stays the reference and the fallback: `available` says when the kernel runs (built,
loadable, and MOMENTBA_NO_FASTPATH unset). One float64 build, no instruction-set instances (no
MOMENTBA_FASTPATH_ISA): the same code runs on every x86-64 CPU. Results differ from numpy's by the
order of the sums only (~1e-15 relative).
"""
from __future__ import annotations

import ctypes
import functools
import logging
from pathlib import Path

import numpy as np

from momentba_plugin import native
from momentba_plugin.errors import SolverError

log = logging.getLogger(__name__)

_LIB_NAME = "_fastba"
#: MBA_ABI of the _fastba.c this module was written for
_ABI = 1


@functools.cache
def _library():
    """The loaded ctypes library (loaded once), or None when it is absent or broken."""
    path = native.library_path(Path(__file__).resolve().parent, _LIB_NAME)
    lib = native.open_library(path, "BA fast path", "numpy")
    if lib is None:
        return None
    if not hasattr(lib, "mba_abi") or lib.mba_abi() != _ABI:
        log.warning("BA fast path %s was built from another version of _fastba.c; rebuild it with "
                    "`pip install -e .`; using numpy", path)
        return None
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.mba_linearize.argtypes = [i64] * 6 + [ptr] * 9 + [ctypes.c_double, ctypes.c_int] + [ptr] * 5
    lib.mba_squared_errors.argtypes = [i64] * 3 + [ptr] * 9
    lib.mba_reduce.argtypes = [i64, i64, i64, ptr, ptr, ptr, ptr, i64] + [ptr] * 8
    lib.mba_reduce_rhs.argtypes = lib.mba_back_substitute.argtypes = [i64, i64, i64] + [ptr] * 5
    for fn in (lib.mba_linearize, lib.mba_squared_errors, lib.mba_reduce, lib.mba_reduce_rhs, lib.mba_back_substitute):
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


def linearize(fc: np.ndarray, fp: np.ndarray, n_cam: int, n_pt: int, n_cross: int, T: np.ndarray, X: np.ndarray,
              cam: np.ndarray, pt: np.ndarray, uv_t: np.ndarray, U_t: np.ndarray, K: np.ndarray, huber_k: float,
              exact: bool):
    """(Hcc (F, 6, 6), gc (F, 6), Hpp (P, 3, 3), gp (P, 3), Hcp (6, 3, B)) of `lm._State.linearize`
    at poses T (M, 4, 4) T_cw and world points X (Pw, 3): observations' pose / point indices cam,
    pt (O,) int64, pixels uv_t (2, O), whitening rows U_t (3, O), K = (fx, fy, cx, cy), Huber
    threshold huber_k on |e| (inf: plain least squares), ``exact``: the exact Huber Hessian's
    projection (else IRLS); fc / fp (O,) int64 free camera / point ids (-1: fixed) of F = n_cam
    cameras and P = n_pt points, B = n_cross observations with both (`schur.Structure`'s)."""
    T, X, uv_t, U_t, K = (_f64(a) for a in (T, X, uv_t, U_t, K))
    Hcc, gc = np.empty((n_cam, 6, 6)), np.empty((n_cam, 6))
    Hpp, gp = np.empty((n_pt, 3, 3)), np.empty((n_pt, 3))
    Hcp = np.empty((6, 3, n_cross))
    _call("mba_linearize", len(cam), len(T), len(X), n_cam, n_pt, n_cross, _ptr(cam), _ptr(pt), _ptr(fc), _ptr(fp),
          _ptr(T), _ptr(X), _ptr(uv_t), _ptr(U_t), _ptr(K), float(huber_k), int(bool(exact)), _ptr(Hcc), _ptr(gc),
          _ptr(Hpp), _ptr(gp), _ptr(Hcp))
    return Hcc, gc, Hpp, gp, Hcp


def squared_errors(T: np.ndarray, X: np.ndarray, cam: np.ndarray, pt: np.ndarray, uv_t: np.ndarray,
                   U_t: np.ndarray, K: np.ndarray):
    """(s (O,) = |e|^2 of the whitened residuals, depth (O,) m: the camera-frame z) per observation, as
    `lm._State.evaluate` computes them; arguments as `linearize`'s."""
    T, X, uv_t, U_t, K = (_f64(a) for a in (T, X, uv_t, U_t, K))
    s, depth = np.empty(len(cam)), np.empty(len(cam))
    _call("mba_squared_errors", len(cam), len(T), len(X), _ptr(cam), _ptr(pt), _ptr(T), _ptr(X), _ptr(uv_t),
          _ptr(U_t), _ptr(K), _ptr(s), _ptr(depth))
    return s, depth


def reduce(bc: np.ndarray, bp: np.ndarray, by_point: np.ndarray, point_starts: np.ndarray, Hcc, Hpp, Hcp,
           factors=None):
    """(S (6F, 6F), M (P, 3, 3), ok (P,) bool, Gt (B, 3, 6)) of `schur.ReducedSystem`: the reduced
    camera matrix ``Hcc - sum G G^T`` with ``G^T = M Hcp^T`` per cross observation, M the inverse
    Cholesky factor of each (damped) point block Hpp (zero and ok False where not positive definite)
    or the given ``factors`` (P, 3, 3). bc / bp (B,) int64: camera / point of each cross observation;
    ``by_point`` (B,) groups them by point, group g = by_point[point_starts[g]:point_starts[g + 1]]."""
    Hcc, Hpp, Hcp = _f64(Hcc), _f64(Hpp), _f64(Hcp)
    F, P, B = len(Hcc), len(Hpp), len(bc)
    factors = None if factors is None else _f64(factors)
    S, M = np.empty((6 * F, 6 * F)), np.empty((P, 3, 3))
    ok, Gt = np.empty(P, np.uint8), np.empty((B, 3, 6))
    _call("mba_reduce", F, P, B, _ptr(bc), _ptr(bp), _ptr(by_point), _ptr(point_starts), len(point_starts) - 1,
          _ptr(Hcc), _ptr(Hpp), _ptr(Hcp), _ptr(factors), _ptr(M), _ptr(ok), _ptr(Gt), _ptr(S))
    return S, M, ok.astype(bool), Gt


def reduce_rhs(bc, bp, Gt: np.ndarray, z: np.ndarray, rhs: np.ndarray) -> None:
    """rhs (6F,) -= G z in place (ReducedSystem.solve's reduced right-hand side); z (P, 3)."""
    F, P = rhs.size // 6, len(z)
    _call("mba_reduce_rhs", F, P, len(bc), _ptr(bc), _ptr(bp), _ptr(Gt), _ptr(_f64(z)), _ptr(rhs))


def back_substitute(bc, bp, Gt: np.ndarray, dc: np.ndarray, z: np.ndarray) -> None:
    """z (P, 3) -= G^T dc in place (ReducedSystem.solve's back substitution); dc (6F,)."""
    F, P = dc.size // 6, len(z)
    _call("mba_back_substitute", F, P, len(bc), _ptr(bc), _ptr(bp), _ptr(Gt), _ptr(_f64(dc)), _ptr(z))
