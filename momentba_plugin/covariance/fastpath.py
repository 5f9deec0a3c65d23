"""Optional compiled fast path of the covariance step: `_fastpeaks.c`, loaded with ctypes.

The kernel does, per float32 map and in one visit, what `peak.subpixel_peak` and
`moments.window_moments` do in torch (argmax, 3x3 sub-pixel fit, the nine windowed moments, flags,
eigenvalue clamp). The torch code stays the reference and the fallback: `eligible` says when the
kernel may stand in for it (library built, MOMENTBA_NO_FASTPATH unset, CPU float32 contiguous maps,
no autograd). One call per batch: the library spreads the N maps over up to
`torch.get_num_threads()` threads itself (its own persistent helper threads, chunks of maps taken in
turn; ctypes releases the GIL during the call).

Instruction set: on x86-64 (GCC >= 11) the library holds an SSE2, an AVX2 + FMA and an AVX-512
instance of the kernel and runs the widest the CPU has, except that the SSE2 instance is not used by
default (no faster than torch: a CPU without AVX2 takes the torch path). MOMENTBA_FASTPATH_ISA =
sse2 | avx2 | avx512 runs that instance instead (the SSE2 one included), so that one machine can test
the code paths of other CPUs; a name the CPU does not run, or any other value, is a ConfigError naming
the variable (raised by `available` / `eligible`, i.e. at the first covariance computed).
MOMENTBA_NO_FASTPATH=1 wins over it (torch path; the value's spelling is still checked).

The library is built by `pip install -e .` (setup.py, optional: without a compiler the torch path
runs alone).
"""
from __future__ import annotations

import ctypes
import logging
import os
import platform
import threading
from pathlib import Path
from typing import NamedTuple

import torch

from momentba_plugin import native
from momentba_plugin.errors import ConfigError, SolverError

log = logging.getLogger(__name__)

#: set to 1 to disable the compiled kernels (`native.ENV_DISABLE`, re-exported here)
ENV_DISABLE = native.ENV_DISABLE
#: sse2 | avx2 | avx512: run that instance of the kernel (unset or empty: the widest the CPU runs)
ENV_ISA = "MOMENTBA_FASTPATH_ISA"
#: instance names, by the C side's instance code (mb_instance, mb_supports, mb_select)
ISA_CODES = {"sse2": 1, "avx2": 2, "avx512": 3}
#: what `covariance` computes (bits of the kernel's mode argument)
LOCATE, MOMENTS = 1, 2

_LIB_NAME = "_fastpeaks"
#: MB_ABI of the _fastpeaks.c this module was written for
_ABI = 3
#: mb_instance() of the SSE2 instance, and of a build without instances (compilers other than GCC
#: >= 11): on x86-64 both are baseline SSE2 code, 2.7 us per 41x41 map (no faster than torch's ~3)
_SSE2_ONLY, _PORTABLE = 1, 0
_lock = threading.Lock()
#: "lib": the ctypes library or None; "fn": mb_covariance; "max_side": int; "auto": the instance code
#: run when ENV_ISA is unset (None: torch); "selected": the code last given to mb_select
_state: dict = {}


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


def _library():
    """The loaded ctypes library (loaded once), or None when it is absent or broken."""
    if "lib" not in _state:
        with _lock:
            if "lib" not in _state:
                _state["lib"] = _load()
    return _state["lib"]


def _load():
    lib = native.load_library(Path(__file__).resolve().parent, _LIB_NAME, "covariance fast path", "torch", "mb_abi",
                              _ABI)
    if lib is None:
        return None
    if lib.mb_param_count() != len(KernelParams._fields):
        log.warning("covariance fast path: the built _fastpeaks.c takes %d parameters, this module passes %d; "
                    "rebuild it with `pip install -e .`; using torch", lib.mb_param_count(), len(KernelParams._fields))
        return None
    code = int(lib.mb_instance())
    if code == _SSE2_ONLY or (code == _PORTABLE and platform.machine() in ("x86_64", "AMD64")):
        log.info("covariance fast path: baseline x86-64 code only (no AVX2/FMA), slower than torch; using torch "
                 "unless %s names an instance", ENV_ISA)
        _state["auto"] = None
    else:
        _state["auto"] = code
    _state["selected"] = code
    _state["max_side"] = int(lib.mb_max_side())
    fn = lib.mb_covariance
    ptr = ctypes.c_void_p
    fn.argtypes = [ptr, ptr, ctypes.c_int64, ctypes.c_int32, ctypes.c_int32, ctypes.c_int32,
                   ctypes.POINTER(ctypes.c_double)] + [ptr] * 8 + [ctypes.c_int32]
    fn.restype = ctypes.c_int
    _state["fn"] = fn
    return lib


def built() -> bool:
    """True when the compiled kernel is built and loads (whatever the environment variables say)."""
    return _library() is not None


def supported_instances() -> tuple[str, ...]:
    """Names (ISA_CODES) of the kernel instances this CPU runs, narrowest first; () when the library
    is not built or has no per-ISA instances (a portable build)."""
    lib = _library()
    if lib is None:
        return ()
    return tuple(name for name, code in ISA_CODES.items() if lib.mb_supports(code))


def _requested_code() -> int | None:
    """The instance code ENV_ISA asks for (None: unset or empty); ConfigError for a value that is not
    an instance name, or one this library or CPU cannot run."""
    value = os.environ.get(ENV_ISA, "").strip()
    if not value:
        return None
    name = value.lower()
    if name not in ISA_CODES:
        raise ConfigError(f"{ENV_ISA}={value!r}: expected one of {', '.join(ISA_CODES)} (or unset: the widest "
                          f"instance of the covariance kernel this CPU runs)")
    if native.disabled():
        return None
    if name not in supported_instances():
        if not built():
            why = "the compiled covariance kernel is not built (pip install -e . builds it)"
        elif not supported_instances():
            why = "the covariance kernel was built without per-ISA instances (needs GCC >= 11 on x86-64)"
        else:
            why = f"this CPU does not run it (it runs: {', '.join(supported_instances())})"
        raise ConfigError(f"{ENV_ISA}={value!r}: {why}")
    return ISA_CODES[name]


def requested_isa() -> str | None:
    """The instance name ENV_ISA asks for, checked as `instance` checks it (ConfigError for a bad
    value); None when it is unset or empty or MOMENTBA_NO_FASTPATH=1. The tracker's correlation kernel
    (frontend.fastcorr) follows the same variables."""
    code = _requested_code()
    return None if code is None else next(name for name, c in ISA_CODES.items() if c == code)


def _active_code() -> int | None:
    """The instance code the next kernel call runs, or None for the torch path (see `instance`)."""
    requested = _requested_code()
    if native.disabled() or not built():
        return None
    return _state["auto"] if requested is None else requested


def instance() -> str | None:
    """Name of the kernel instance the next call runs (ISA_CODES; 'portable' for a build without
    instances), or None when the torch path runs (not built, MOMENTBA_NO_FASTPATH=1, or a CPU without
    AVX2 and ENV_ISA unset). ConfigError for a bad ENV_ISA value."""
    code = _active_code()
    if code is None:
        return None
    return next((name for name, c in ISA_CODES.items() if c == code), "portable")


def available() -> bool:
    """True when the compiled kernel runs for eligible maps: built, loads, MOMENTBA_NO_FASTPATH not 1,
    and an instance to run (`instance`). ConfigError for a bad MOMENTBA_FASTPATH_ISA value."""
    return instance() is not None


def _select(code: int) -> None:
    """Make instance `code` the one mb_covariance runs (no-op when it already is)."""
    if _state["selected"] != code:
        with _lock:  # (the library is loaded: `_active_code` said so)
            if _state["lib"].mb_select(code) != 0:
                raise ConfigError(f"{ENV_ISA}: this CPU does not run kernel instance {code}")
            _state["selected"] = code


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
    active = _active_code()
    if active is None:
        raise SolverError("covariance fast path: called while it is not available (see fastpath.available)")
    _select(active)
    code = _state["fn"](ptrs[0], ptrs[1], N, H, W, mode, c_params, *ptrs[2:], torch.get_num_threads())
    if code:
        raise SolverError(f"covariance fast path: kernel returned {code} for maps {tuple(C.shape)} "
                          f"(-1: side outside [1, {_state['max_side']}], -2: out of memory)")
    return out


def pool_helpers() -> int:
    """Helper threads the library has started so far in this process (0 in a fresh fork child)."""
    return int(_library().mb_pool_helpers()) if built() else 0
