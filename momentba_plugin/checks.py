"""Argument checks shared by the public API (`SimilarityTracker.track`, `moment_covariance`,
`solve_ba`, `solve_pose`, `ba_layer`, the camera model, the pyslam adapters).

Each check raises the caller's `MomentBAError` subclass (``error=``: `SolverError` in the BA,
`ConfigError` in the front-end and the covariance, `GeometryError` in the camera) with a message that
names the argument and what was wrong: the dtype, the shape, which rows are not finite, which indices
are out of range. They are cheap -- one dtype test, one shape test and at most one pass over the
data (``isfinite``, ``min``/``max``) -- because the VO calls them on every frame
(benchmarks/bench_checks.py measures it). numpy only; the torch variant imports torch when called.
"""
from __future__ import annotations

import math

import numpy as np

#: numpy dtype kinds accepted as real numbers: signed / unsigned integers and floats (not bool,
#: complex, strings or objects)
_REAL_KINDS = "iuf"


def _describe(x) -> str:
    """'ndarray (3, 2) complex128' / 'str' style description of a bad argument."""
    shape = getattr(x, "shape", None)
    dtype = getattr(x, "dtype", None)
    text = type(x).__name__
    if shape is not None:
        text += f" {tuple(shape)}"
    if dtype is not None:
        text += f" {dtype}"
    return text


def row_list(mask: np.ndarray, limit: int = 10) -> str:
    """'[0, 3, 7]' (at most `limit` indices, then ' ...') of the True entries of a 1-D mask."""
    idx = np.flatnonzero(mask)
    return f"{idx[:limit].tolist()}{' ...' if idx.size > limit else ''}"


def as_real(x, name: str, *, error) -> np.ndarray:
    """``x`` as a float64 numpy array of any shape; `error` when it is None or not real numbers
    (bool, complex, strings, ragged lists)."""
    if x is None:
        raise error(f"{name}: expected an array of real numbers, got None")
    a = x if isinstance(x, np.ndarray) else _from_sequence(x, name, error)
    if a.dtype.kind not in _REAL_KINDS:
        if a.dtype.kind == "O" and a.size == 0:
            return np.zeros(a.shape)
        raise error(f"{name}: expected real numbers (an integer or float array), got {_describe(x)}")
    return a if a.dtype == np.float64 else a.astype(np.float64)


def _from_sequence(x, name: str, error) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "numpy"):          # a torch tensor
        x = x.detach().cpu()
        x = x.double() if x.is_floating_point() else x
        return x.numpy()
    try:
        return np.asarray(x)
    except (TypeError, ValueError) as exc:                   # ragged nesting
        raise error(f"{name}: cannot read {_describe(x)} as an array ({exc})") from None


def real_array(x, name: str, tail: tuple = (), *, error, n: int | None = None, finite: bool = True,
               what: str = "", item: str = "rows") -> np.ndarray:
    """``x`` as a float64 array of shape (N, *tail) (N = n when given). An empty input ([] or size 0)
    is a valid (0, *tail) when n is None or 0. ``finite``: NaN/inf entries are an error naming the
    rows (called ``item`` in the message: "poses", "observations", ...). ``what``: a unit or
    convention appended to the shape in messages (e.g. "px, x = column")."""
    a = as_real(x, name, error=error)
    if a.size == 0 and n in (None, 0) and (a.ndim == 1 or (a.ndim == 1 + len(tail) and a.shape[0] == 0)):
        return np.zeros((0,) + tuple(tail))
    if a.ndim != 1 + len(tail) or a.shape[1:] != tuple(tail) or (n is not None and a.shape[0] != n):
        want = ", ".join([str(n) if n is not None else "N"] + [str(t) for t in tail])
        unit = f" ({what})" if what else ""
        raise error(f"{name}: expected shape ({want}{',' if not tail else ''}){unit}, got {a.shape}")
    if finite and not all_finite(a):
        bad = nonfinite_rows(a)
        raise error(f"{name}: {int(bad.sum())} of {len(a)} {item} are not finite (NaN or inf): {item} {row_list(bad)}")
    return a


def all_finite(a: np.ndarray) -> bool:
    """No NaN or inf in a float array: one summing pass without a temporary (a finite sum proves it;
    an infinite or NaN one -- or an overflow of huge finite values -- is settled by isfinite)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return math.isfinite(float(np.add.reduce(a, axis=None))) or bool(np.isfinite(a).all())


def nonfinite_rows(a: np.ndarray) -> np.ndarray:
    """(N,) bool: rows of an (N, ...) array with a NaN or inf entry."""
    ok = np.isfinite(a)
    return ~ok.reshape(len(a), -1).all(axis=1) if a.ndim > 1 else ~ok


def index_array(x, name: str, size: int, *, error, n: int | None = None) -> np.ndarray:
    """Indices into ``size`` items as a 1-D int64 array (length n when given): integer dtype, or
    floats with integral values; every value in [0, size)."""
    if x is None:
        raise error(f"{name}: expected a 1-D array of integer indices, got None")
    a = x if isinstance(x, np.ndarray) else _from_sequence(x, name, error)
    if a.size == 0 and n in (None, 0):
        return np.zeros(0, dtype=np.int64)
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        raise error(f"{name}: expected shape ({n if n is not None else 'N'},) of integer indices, got {a.shape}")
    if a.dtype.kind in "iu":
        idx = a.astype(np.int64, copy=False)
    elif a.dtype.kind == "f" and np.isfinite(a).all() and (a == np.round(a)).all():
        idx = a.astype(np.int64)
    else:
        raise error(f"{name}: expected integer indices, got {_describe(x)}"
                    + (" with non-integral values" if a.dtype.kind == "f" else ""))
    if idx.size:
        lo, hi = idx.min(), idx.max()
        if lo < 0 or hi >= size:
            bad = (idx < 0) | (idx >= size)
            raise error(f"{name}: indices must lie in [0, {size}), got values from {lo} to {hi} "
                        f"(entries {row_list(bad)})")
    return idx


def number(x, name: str, *, error, minimum: float | None = None, strict: bool = False,
           maximum: float | None = None, allow_inf: bool = False) -> float:
    """A real number as float: Python / numpy scalars and one-element real arrays or tensors (not
    bool, complex or strings); finite unless ``allow_inf``, >= minimum (> when ``strict``), < maximum
    when given."""
    kind = getattr(getattr(x, "dtype", None), "kind", None)          # numpy scalars and arrays
    if kind is None and hasattr(x, "is_floating_point"):             # torch tensors
        kind = "f" if x.is_floating_point() else ("c" if x.is_complex() else ("b" if x.dtype is _torch_bool() else "i"))
    if isinstance(x, (bool, str, bytes, complex)) or (kind is not None and kind not in _REAL_KINDS) \
            or getattr(x, "ndim", 0) or not hasattr(x, "__float__"):
        raise error(f"{name}: expected a number, got {x!r}")
    v = float(x)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise error(f"{name}: expected a finite number, got {x!r}")
    if minimum is not None and (v < minimum or (strict and v == minimum)):
        raise error(f"{name}: expected a number {'>' if strict else '>='} {minimum:g}, got {x!r}")
    if maximum is not None and v >= maximum:
        raise error(f"{name}: expected a number < {maximum:g}, got {x!r}")
    return v


def _torch_bool():
    import torch

    return torch.bool


def integer(x, name: str, *, error, minimum: int = 0) -> int:
    """An integer (Python or numpy, not bool) >= minimum."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x < minimum:
        raise error(f"{name}: expected an integer >= {minimum}, got {x!r}")
    return int(x)


#: largest deviation of R R^T from I (and of a pose's last row from (0, 0, 0, 1)) accepted in a pose
POSE_TOL = 1e-6


def rigid_transforms(x, name: str, *, error) -> np.ndarray:
    """(M, 4, 4) float64 rigid transforms: finite, rotation block orthonormal with det +1 and last
    row (0, 0, 0, 1), each within POSE_TOL; messages name the poses."""
    T = real_array(x, name, (4, 4), error=error, item="poses")
    R = T[:, :3, :3]
    D = R @ np.swapaxes(R, 1, 2)
    D[:, _DIAG, _DIAG] -= 1.0                                             # R R^T - I
    bad = (np.abs(D).max(axis=(1, 2), initial=0.0) > POSE_TOL) | (np.linalg.det(R) <= 0)   # det -1: a reflection
    if bad.any():
        raise error(f"{name}: rotation block not orthonormal with det +1 (tolerance {POSE_TOL:g}) at poses "
                    f"{row_list(bad)}")
    bottom = np.abs(T[:, 3] - _LAST_ROW).max(axis=1, initial=0.0) > POSE_TOL
    if bottom.any():
        raise error(f"{name}: last row must be (0, 0, 0, 1) at poses {row_list(bottom)}")
    return T


_DIAG = np.arange(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def real_tensor(x, name: str, tail: tuple = (), *, error, like=None, n: int | None = None, finite: bool = True):
    """torch counterpart of `real_array` that keeps autograd: a tensor of shape (N, *tail) with a
    floating dtype (``like``'s dtype and device when given; integer input becomes float64), finite
    unless ``finite`` is False. Accepts tensors and array-likes."""
    import torch

    if isinstance(x, torch.Tensor):
        if x.is_complex() or x.dtype == torch.bool:
            raise error(f"{name}: expected real numbers, got a {x.dtype} tensor")
        t = x
    else:
        t = torch.from_numpy(as_real(x, name, error=error))
    dtype = like.dtype if like is not None else (t.dtype if t.is_floating_point() else torch.float64)
    t = t.to(dtype=dtype, device=like.device if like is not None else t.device)
    if t.numel() == 0 and n in (None, 0) and (t.ndim == 1 or (t.ndim == 1 + len(tail) and t.shape[0] == 0)):
        return t.reshape((0,) + tuple(tail))
    if t.ndim != 1 + len(tail) or tuple(t.shape[1:]) != tuple(tail) or (n is not None and t.shape[0] != n):
        want = ", ".join([str(n) if n is not None else "N"] + [str(s) for s in tail])
        raise error(f"{name}: expected shape ({want}{',' if not tail else ''}), got {tuple(t.shape)}")
    if finite:
        cpu = t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
        values = t.detach().numpy() if cpu else t.detach()       # numpy: ~4x less overhead on small arrays
        if not bool((np.isfinite(values) if cpu else torch.isfinite(values)).all()):
            bad = nonfinite_rows(t.detach().cpu().double().numpy())
            raise error(f"{name}: {int(bad.sum())} of {t.shape[0]} rows are not finite (NaN or inf): "
                        f"rows {row_list(bad)}")
    return t
