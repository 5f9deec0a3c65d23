"""Finding and opening the package's optional compiled libraries (plain C, loaded with ctypes).

Three kernels are built by `pip install -e .` (setup.py, each optional): the covariance step's
(`covariance/_fastpeaks.c`), the tracker's correlations (`frontend/_fastcorr.c`) and the BA's normal
equations (`ba/_fastba.c`). Each module that wraps one keeps the numpy / torch code as the reference
and the fallback; ``MOMENTBA_NO_FASTPATH=1`` runs that code instead of every kernel. This module
imports neither torch nor numpy, so that the BA (which runs without torch) can use it.
"""
from __future__ import annotations

import ctypes
import importlib.machinery
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

#: set to 1 to disable the compiled kernels (tests of the numpy / torch paths; users who distrust them)
ENV_DISABLE = "MOMENTBA_NO_FASTPATH"


def disabled() -> bool:
    """True when MOMENTBA_NO_FASTPATH=1 asks for the numpy / torch code."""
    return os.environ.get(ENV_DISABLE, "") == "1"


def library_path(folder: Path, name: str) -> Path | None:
    """The built library `name` in `folder`, with any of the interpreter's extension suffixes, or None."""
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = Path(folder) / f"{name}{suffix}"
        if path.is_file():
            return path
    return None


def open_library(path: Path | None, what: str, fallback: str):
    """ctypes.CDLL(path), or None (logged: `what` not built / not loadable, `fallback` runs) when path
    is None or the library does not load."""
    if path is None:
        log.debug("%s not built; using %s", what, fallback)
        return None
    try:
        return ctypes.CDLL(str(path))
    except OSError as exc:
        log.warning("%s %s could not be loaded (%s); using %s", what, path, exc, fallback)
        return None


def load_library(folder: Path, name: str, what: str, fallback: str, abi_function: str, abi: int):
    """The library `name` in `folder` opened (`library_path`, `open_library`), or None: not built, not
    loadable, or built from another version of its source (``abi_function()`` != ``abi``; logged
    with the way to rebuild it)."""
    path = library_path(folder, name)
    lib = open_library(path, what, fallback)
    if lib is None:
        return None
    if not hasattr(lib, abi_function) or getattr(lib, abi_function)() != abi:
        log.warning("%s %s was built from another version of %s.c; rebuild it with `pip install -e .`; using %s",
                    what, path, name, fallback)
        return None
    return lib
