"""Optional compiled fast path of the tracker's correlations: `_fastcorr.c`, loaded with ctypes.

`ncc_maps` and `descriptor_maps` compute, one map after the other from the images themselves, what
`ncc_response.ncc_maps` and `correlation.correlate_windows` compute with window copies, a torch
depthwise convolution and batched matrix products; `ambiguous` is `ambiguity.ambiguous` (the ratio
test) on chosen maps without copying them. Those stay the reference and the fallback (`available`
says when the kernel runs). Inside `kernel_threads(n)` the maps are split into n bands of image
rows computed at once, one on the calling thread and the rest on a pool's threads (ctypes releases
the GIL); each map is computed alone either way, so the outputs are bit-identical to one thread's.

It follows the covariance kernel's variables (`covariance.fastpath`): MOMENTBA_NO_FASTPATH=1 runs
the numpy / torch code; MOMENTBA_FASTPATH_ISA = sse2 | avx2 | avx512 runs that instance (a bad value
is a ConfigError); unset, the widest instance the CPU runs, SSE2 included (unlike the covariance
kernel's, the SSE2 instance is faster than the torch code it replaces). Built by `pip install -e .`
(setup.py, optional: without a compiler the numpy / torch code runs alone).
"""
from __future__ import annotations

import ctypes
import functools
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from momentba_plugin import native
from momentba_plugin.covariance import fastpath
from momentba_plugin.errors import ConfigError, SolverError

_LIB_NAME = "_fastcorr"
#: MC_ABI of the _fastcorr.c this module was written for
_ABI = 3
#: "compiled": mc_compiled() of the loaded library (bit c: instance code c is in it); "threads":
#: the bands the maps are split into (`kernel_threads`); "pool", "pool_size": the threads beside the caller's
_state: dict = {"threads": 1}


def _load():
    lib = native.load_library(Path(__file__).resolve().parent, _LIB_NAME, "correlation fast path", "numpy / torch",
                              "mc_abi", _ABI)
    if lib is None:
        return None
    ptr, i32, i64 = ctypes.c_void_p, ctypes.c_int32, ctypes.c_int64
    lib.mc_ncc_maps.argtypes = [i32, ptr, i32, i32, ptr, ptr, i32, i32, i64, ptr, ptr, ptr, i32, i32, ptr, ptr]
    lib.mc_descriptor_maps.argtypes = [i32, ptr, i32, i32, i32, i64, ptr, ptr, ptr, i32, i32, i32, i32, ptr, ptr]
    lib.mc_ambiguous.argtypes = [i32, ptr, ptr, i32, i32, i64, ptr, ctypes.c_float, ctypes.c_double, ptr]
    lib.mc_ncc_maps.restype = lib.mc_descriptor_maps.restype = lib.mc_ambiguous.restype = ctypes.c_int
    _state["compiled"] = int(lib.mc_compiled())
    _state["max_radius"], _state["max_patch"] = int(lib.mc_max_radius()), int(lib.mc_max_patch())
    return lib


@functools.cache
def _library():
    """The loaded ctypes library (loaded once), or None when it is absent or broken."""
    return _load()


def _active_code() -> int | None:
    """The instance code the next call runs, or None for the numpy / torch path: the one
    MOMENTBA_FASTPATH_ISA names, else the widest the CPU runs (as `fastpath.supported_instances`
    says, SSE2 included); 0 in a portable build (no per-ISA instances)."""
    requested = fastpath.requested_isa()  # checks MOMENTBA_FASTPATH_ISA's value
    if native.disabled() or _library() is None:
        return None
    compiled = _state["compiled"]
    if compiled == 1:
        return 0
    names = [requested] if requested else reversed(fastpath.supported_instances())
    return next((fastpath.ISA_CODES[n] for n in names if compiled >> fastpath.ISA_CODES[n] & 1), None)


def instance() -> str | None:
    """Name of the instance the next call runs (fastpath.ISA_CODES; 'portable' for a build without
    instances), or None when the numpy / torch code runs."""
    code = _active_code()
    if code is None:
        return None
    return next((name for name, c in fastpath.ISA_CODES.items() if c == code), "portable")


def available(search_radius: int = 1, patch_radius: int = 1) -> bool:
    """True when the kernel runs (for maps of this search radius and NCC patch radius)."""
    return (instance() is not None and search_radius <= _state["max_radius"]
            and patch_radius <= _state["max_patch"])


def _call(name: str, *args):
    """Run the library's function `name` with the instance `_active_code` names."""
    code = _active_code()
    if code is None:
        raise SolverError("correlation fast path: called while it is not available (see fastcorr.available)")
    status = getattr(_library(), name)(code, *args)
    if status:
        raise SolverError(f"correlation fast path: kernel returned {status} (-1: a radius out of range, "
                          f"-2: out of memory, -3: instance {code} not compiled in)")


@contextmanager
def kernel_threads(n: int):
    """Inside the block, `ncc_maps` and `descriptor_maps` run on n threads (the calling one + n - 1
    of a pool that lives as long as the process); restored on exit. The setting is the process's,
    as torch's thread count is. n < 1 is a ConfigError."""
    if int(n) < 1:
        raise ConfigError(f"correlation kernel threads: expected an integer >= 1, got {n!r}")
    before = _state["threads"]
    _state["threads"] = int(n)
    try:
        yield
    finally:
        _state["threads"] = before


def _call_in_bands(name: str, head: tuple, order: np.ndarray, tail: tuple) -> None:
    """`_call(name, *head, len(part), part, *tail)` for the bands `part` of `order` (maps by image
    row), on `kernel_threads` threads at once; the kernels write each map by its index."""
    bands = np.array_split(order, min(_state["threads"], max(len(order), 1)))
    if len(bands) == 1:
        _call(name, *head, len(order), _ptr(order), *tail)
        return
    pool, size = _state.get("pool"), _state.get("pool_size", 0)
    if size < len(bands) - 1:
        if pool is not None:
            pool.shutdown(wait=True)
        pool = _state["pool"] = ThreadPoolExecutor(len(bands) - 1, thread_name_prefix="momentba-fastcorr")
        _state["pool_size"] = len(bands) - 1
    others = [pool.submit(_call, name, *head, len(b), _ptr(b), *tail) for b in bands[1:]]
    try:
        _call(name, *head, len(bands[0]), _ptr(bands[0]), *tail)
    finally:
        for f in others:
            f.result()  # waits for every band; re-raises a band's SolverError


def _row_order(origin: np.ndarray) -> np.ndarray:
    """(N,) int64 order of the maps by image row, then column, of their origin (cache locality)."""
    return np.ascontiguousarray(np.lexsort((origin[:, 0], origin[:, 1])), np.int64)


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.c_void_p)


def ncc_maps(ref_grey: np.ndarray, cur_grey: np.ndarray, cur_inv_norm: np.ndarray, points: np.ndarray,
             origin: np.ndarray, patch_radius: int, search_radius: int) -> tuple[np.ndarray, np.ndarray]:
    """(response (N, S, S) float32, valid (N, S, S) bool) as `ncc_response.ncc_maps`: ref_grey,
    cur_grey (H, W) float32 images, cur_inv_norm (Hc, Wc) float32 (NccImage's), points (N, 2) float64
    ref px, origin (N, 2) int64 image position of each map's cell (0, 0)."""
    ref = np.ascontiguousarray(ref_grey, np.float32)
    cur = np.ascontiguousarray(cur_grey, np.float32)
    inv = np.ascontiguousarray(cur_inv_norm, np.float32)
    pts = np.ascontiguousarray(points, np.float64)
    org = np.ascontiguousarray(origin, np.int64)
    n, S = len(pts), 2 * search_radius + 1
    resp = np.empty((n, S, S), np.float32)
    valid = np.empty((n, S, S), np.bool_)
    _call_in_bands("mc_ncc_maps", (_ptr(ref), ref.shape[0], ref.shape[1], _ptr(cur), _ptr(inv), cur.shape[0],
                                   cur.shape[1]), _row_order(org),
                   (_ptr(pts), _ptr(org), patch_radius, search_radius, _ptr(resp), _ptr(valid)))
    return resp, valid


def descriptor_maps(desc_map: np.ndarray, ref_desc: np.ndarray, origin: np.ndarray, search_radius: int,
                    stride: int, image_shape) -> tuple[np.ndarray, np.ndarray]:
    """(response (N, S, S) float32, valid (N, S, S) bool) as `correlation.correlate_windows`:
    desc_map (h, w, D) float32, ref_desc (N, D) float32, origin (N, 2) int64 = rint of the window
    centres (x, y) image px, image_shape (H, W) of the image the map describes."""
    desc = np.ascontiguousarray(desc_map, np.float32)
    ref = np.ascontiguousarray(ref_desc, np.float32)
    org = np.ascontiguousarray(origin, np.int64)
    h, w, d = desc.shape
    n, S = len(ref), 2 * search_radius + 1
    resp = np.empty((n, S, S), np.float32)
    valid = np.empty((n, S, S), np.bool_)
    _call_in_bands("mc_descriptor_maps", (_ptr(desc), h, w, d), _row_order(org),
                   (_ptr(ref), _ptr(org), search_radius, stride, int(image_shape[0]), int(image_shape[1]), _ptr(resp),
                    _ptr(valid)))
    return resp, valid


def ambiguous(response: np.ndarray, valid: np.ndarray, rows: np.ndarray, margin: float, exclude: float) -> np.ndarray:
    """(M,) bool `ambiguity.ambiguous(response[rows], valid[rows], margin, exclude)` for maps response
    (N, H, W) float32, valid (N, H, W) bool and rows (M,) indices into N."""
    C = np.ascontiguousarray(response, np.float32)
    V = np.ascontiguousarray(valid, np.bool_)
    idx = np.ascontiguousarray(rows, np.int64)
    out = np.empty(len(idx), np.bool_)
    _call("mc_ambiguous", _ptr(C), _ptr(V), C.shape[1], C.shape[2], len(idx), _ptr(idx),
          np.float32(margin), float(exclude), _ptr(out))
    return out
