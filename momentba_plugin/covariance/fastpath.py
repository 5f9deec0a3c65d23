"""Optional compiled fast path of the covariance step: `_fastpeaks.c`, loaded with ctypes.

The kernel does, per float32 map and in one visit, what `peak.subpixel_peak` and
`moments.window_moments` do in torch (argmax, 3x3 sub-pixel fit, the nine windowed moments, flags,
eigenvalue clamp). The torch code stays the reference and the fallback: `eligible` says when the
kernel may stand in for it (library built, MOMENTBA_NO_FASTPATH unset, CPU float32 contiguous maps,
no autograd). One call per batch: the library spreads the N maps over up to
`torch.get_num_threads()` threads itself (its own persistent helper threads, chunks of maps taken in
turn; ctypes releases the GIL during the call).

The library is built by `pip install -e .` (setup.py, optional: without a compiler the torch path
runs alone).
"""
from __future__ import annotations

import ctypes
import importlib.machinery
import logging
import os
import platform
import threading
from pathlib import Path
from typing import NamedTuple

import torch

from momentba_plugin.errors import SolverError

log = logging.getLogger(__name__)

#: set to 1 to disable the compiled kernel (tests of the torch path; users who distrust it)
ENV_DISABLE = "MOMENTBA_NO_FASTPATH"
#: what `covariance` computes (bits of the kernel's mode argument)
LOCATE, MOMENTS = 1, 2

_LIB_NAME = "_fastpeaks"
#: MB_ABI of the _fastpeaks.c this module was written for
_ABI = 2
#: mb_instance() of the SSE2 instance, and of a build without instances (compilers other than GCC
#: >= 11): on x86-64 both are baseline SSE2 code, 2.7 us per 41x41 map (no faster than torch's ~3)
_SSE2_ONLY, _PORTABLE = 1, 0
_lock = threading.Lock()
_state: dict = {}  # "lib": ctypes function or None, "max_side": int, "helpers": ctypes function


class KernelParams(NamedTuple):
    """Scalars of one kernel call, in the order of the C side's P_ enum."""

    inv_tau: float  #: 1 / tau, 1 / response units
    floor: float  #: lowest logit C/tau - cmax/tau evaluated (`moments.logit_floor`)
    flat_span: float  #: FLAT when max - min over the valid cells is below this (response units)
    z_min: float  #: UNDERFLOW when the windowed mass Z is not above this
    inv2s2: float  #: 1 / (2 sigma_w^2), px^-2
    cell_size: float  #: full-resolution px per map cell
    eig_min: float  #: px^2
    eig_max: float  #: px^2
    rel_degenerate: float  #: `spectral._REL_DEGENERATE`
    tiny: float  #: finfo(float32).tiny, as `spectral.spectral_map` uses it


def library_path() -> Path | None:
    """The built kernel next to this module (any of the interpreter's extension suffixes), or None."""
    here = Path(__file__).resolve().parent
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = here / f"{_LIB_NAME}{suffix}"
        if path.is_file():
            return path
    return None


def _kernel():
    """The ctypes function mb_covariance (loaded once), or None when the library is absent or broken."""
    if "lib" not in _state:
        with _lock:
            if "lib" not in _state:
                _state["lib"] = _load()
    return _state["lib"]


def _load():
    path = library_path()
    if path is None:
        log.debug("covariance fast path not built (no %s* next to %s); using torch", _LIB_NAME, __file__)
        return None
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        log.warning("covariance fast path %s could not be loaded (%s); using torch", path, exc)
        return None
    if not hasattr(lib, "mb_abi") or lib.mb_abi() != _ABI or lib.mb_param_count() != len(KernelParams._fields):
        log.warning("covariance fast path %s was built from another version of _fastpeaks.c; rebuild it with "
                    "`pip install -e .`; using torch", path)
        return None
    if lib.mb_instance() == _SSE2_ONLY or (lib.mb_instance() == _PORTABLE and platform.machine() in ("x86_64", "AMD64")):
        log.info("covariance fast path: baseline x86-64 build (no AVX2/FMA instance), slower than torch; using torch")
        return None
    _state["max_side"] = int(lib.mb_max_side())
    _state["helpers"] = lib.mb_pool_helpers
    fn = lib.mb_covariance
    ptr = ctypes.c_void_p
    fn.argtypes = [ptr, ptr, ctypes.c_int64, ctypes.c_int32, ctypes.c_int32, ctypes.c_int32,
                   ctypes.POINTER(ctypes.c_double)] + [ptr] * 8 + [ctypes.c_int32]
    fn.restype = ctypes.c_int
    return fn


def built() -> bool:
    """True when the compiled kernel is built and loads (whatever MOMENTBA_NO_FASTPATH says)."""
    return _kernel() is not None


def available() -> bool:
    """True when the compiled kernel is built, loads, and MOMENTBA_NO_FASTPATH is not set to 1."""
    return os.environ.get(ENV_DISABLE, "") != "1" and _kernel() is not None


def eligible(C: torch.Tensor, valid: torch.Tensor | None, mu: torch.Tensor | None = None) -> bool:
    """Whether the kernel may replace the torch code for maps C (N, H, W) (checked: see
    `checks.response_maps`), bool mask `valid` and points mu (N, 2): available, CPU, float32,
    contiguous, sides <= the kernel's limit, and no gradient to track."""
    if C.dtype != torch.float32 or C.device.type != "cpu" or not C.is_contiguous() or not available():
        return False
    if max(C.shape[1], C.shape[2]) > _state["max_side"]:
        return False
    if valid is not None and not valid.is_contiguous():
        return False
    if mu is not None and (mu.dtype != torch.float32 or mu.device.type != "cpu" or not mu.is_contiguous()):
        return False
    return not (torch.is_grad_enabled() and (C.requires_grad or (mu is not None and mu.requires_grad)))


def covariance(C: torch.Tensor, valid: torch.Tensor | None, mode: int, params: KernelParams | None = None,
               mu: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Run the kernel on `eligible` maps C (N, H, W).

    mode LOCATE: returns mu (N, 2) (x, y) map cells, peak (N,), peak_flags (N,) int32 (BORDER_PEAK).
    mode MOMENTS (needs params, and mu unless LOCATE): Sigma (N, 2, 2) px^2, eigvals (N, 2) major
    first, raw (N, 2, 2) px^2, mean_offset (N, 2) px, flags (N,) int32 (FLAT NAN EMPTY UNDERFLOW
    CLAMPED_MAX), as `moments.window_moments` defines them.
    """
    N, H, W = C.shape
    f32 = dict(dtype=torch.float32)
    out: dict[str, torch.Tensor] = {}
    if mode & LOCATE:
        out.update(mu=torch.empty((N, 2), **f32), peak=torch.empty(N, **f32),
                   peak_flags=torch.empty(N, dtype=torch.int32))
    elif mu is None:
        raise SolverError("covariance fast path: mu is required when the peaks are not located")
    if mode & MOMENTS:
        out.update(Sigma=torch.empty((N, 2, 2), **f32), eigvals=torch.empty((N, 2), **f32),
                   raw=torch.empty((N, 2, 2), **f32), mean_offset=torch.empty((N, 2), **f32),
                   flags=torch.empty(N, dtype=torch.int32))
    if N == 0:
        return out
    mu_buf = out["mu"] if mode & LOCATE else mu
    ptrs = [None if t is None else t.data_ptr() for t in (
        C, valid, mu_buf, out.get("peak"), out.get("peak_flags"), out.get("Sigma"), out.get("eigvals"),
        out.get("raw"), out.get("mean_offset"), out.get("flags"))]
    c_params = (ctypes.c_double * len(KernelParams._fields))(*(params or [0.0] * len(KernelParams._fields)))
    code = _kernel()(ptrs[0], ptrs[1], N, H, W, mode, c_params, *ptrs[2:], torch.get_num_threads())
    if code:
        raise SolverError(f"covariance fast path: kernel returned {code} for maps {tuple(C.shape)} "
                          f"(-1: side outside [1, {_state['max_side']}], -2: out of memory)")
    return out


def pool_helpers() -> int:
    """Helper threads the library has started so far in this process (0 in a fresh fork child)."""
    return int(_state["helpers"]()) if built() else 0
