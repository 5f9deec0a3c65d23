"""Keep freed memory in the process heap instead of handing it back to the kernel (glibc only).

A track step allocates and frees tens of MB of short-lived arrays (search windows, response maps,
exp buffers), most of them larger than glibc's mmap threshold. glibc returns such blocks to the
kernel on free, so the next step's arrays fault fresh zeroed pages back in: about 4,600 page faults
per 1000-keypoint ncc step. The final 41x41 NCC maps of 1000 keypoints took 21.5 ms of CPU instead
of 13 ms on their own; inside a whole track step the gain is smaller (about 5% CPU for ncc, as
glibc's own adaptive threshold catches part of it; docs/frontend-and-training.md). Raising the mmap and trim
thresholds makes those blocks come from, and go back to, the heap, which is reused warm.

The setting is process-wide and only changes when memory goes back to the kernel: up to
`TRIM_THRESHOLD` bytes of freed heap stay mapped. Set MOMENTBA_KEEP_HEAP=0 to leave malloc alone.
`release_freed_memory` (glibc's malloc_trim(0)) hands every free page back at once: a diagnostic
that separates memory the program holds from memory the allocator keeps (`eval/vo_memory.py
--malloc-trim`; docs/vo.md "Long runs").
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

#: glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: blocks up to this size come from the heap (glibc's maximum on 64-bit: 32 MiB)
MMAP_THRESHOLD = 32 << 20
#: free memory at the top of the heap kept before glibc trims it
TRIM_THRESHOLD = 256 << 20

_applied: bool | None = None
_libc = None


def keep_freed_memory() -> bool:
    """Apply the thresholds once per process; True when they are in force (glibc, not opted out)."""
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def release_freed_memory() -> bool:
    """glibc's malloc_trim(0): every free page of the heap goes back to the kernel (the program's
    own memory is untouched). False where there is no glibc malloc_trim."""
    trim = getattr(_glibc(), "malloc_trim", None)
    if trim is None:
        return False
    trim(0)
    return True


def _glibc():
    """The C library (ctypes), or None where it cannot be loaded."""
    global _libc
    if _libc is None:
        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        except OSError:
            _libc = False
    return _libc or None


def _apply() -> bool:
    if os.environ.get("MOMENTBA_KEEP_HEAP", "1") == "0":
        log.debug("MOMENTBA_KEEP_HEAP=0: malloc thresholds left alone")
        return False
    mallopt = getattr(_glibc(), "mallopt", None)
    if mallopt is None:
        log.debug("no glibc mallopt here: malloc thresholds left alone")
        return False
    ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    log.debug("malloc mmap threshold %d B, trim threshold %d B: %s", MMAP_THRESHOLD, TRIM_THRESHOLD,
              "set" if ok else "refused")
    return ok
