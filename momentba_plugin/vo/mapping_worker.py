"""Workers that solve a keyframe's local BA while the main thread tracks the next frame
(`mapping.pipelined_ba`, see odometry.py for when the result is applied).

A job is the keyword arguments of `solve_ba` (plain numpy arrays and numbers, copied out of the
map); its answer is `run_solver`'s dict (the synchronous path calls `run_solver` itself). Two
workers, one interface (``submit(job)``, ``result() -> dict``, ``close()``):

- `ProcessWorker` ("process", the default): a persistent child Python process that imports only
  numpy / scipy and `momentba_plugin.ba` (this file is loaded by path, so neither the VO package nor
  torch is imported there), with one BLAS / OpenMP thread; jobs and answers are pickled over its
  stdin / stdout. The BA is numpy on many small arrays, i.e. it holds the GIL: only a process
  really runs beside the tracker. The child ignores SIGINT / SIGTERM (the parent stops it after
  finishing its frame, as `momentba run` does) and exits when its stdin closes, so a parent that
  dies leaves no process behind.
- `ThreadWorker` ("thread"): one background thread in this process.

A worker that fails, exits or exceeds ``timeout_s`` on a job is a SolverError in ``result()``,
never a hang.
"""
from __future__ import annotations

import functools
import logging
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path

from momentba_plugin.errors import SolverError

log = logging.getLogger(__name__)

#: seconds a worker may take for one local BA before it is declared failed (a TartanAir window
#: takes about 0.03 s; the first job also waits for the child's imports, about 0.5 s)
DEFAULT_TIMEOUT_S = 120.0
#: what `run_solver` returns from the BAResult
OUTPUT_FIELDS = ("T_cw", "points", "inliers", "cost_initial", "cost_final", "time_s")
_HEADER = struct.Struct("<Q")  # message length in bytes, then a pickle
_SINGLE_THREAD = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
#: pipe capacity asked for (Linux; the default 64 KiB is below a TartanAir job's ~130 KiB, so
#: sending would wait for the child to be scheduled and read)
PIPE_BYTES = 1 << 20


def run_solver(job: dict) -> dict:
    """`solve_ba(**job)` with one BLAS thread; returns the fields of OUTPUT_FIELDS as a dict (arrays
    float64 / bool).

    One thread, as in the process worker: a local BA's dense products (the reduced camera system,
    6 x keyframes rows) are too small for OpenBLAS's threads to pay, and its waiting threads cost
    several times the solve where the cores are busy (TartanAir P000, ncc, 30 frames on a 2-core
    machine under load: local BA 266 ms per frame with two OpenBLAS threads, 42 ms with one;
    docs/vo.md "Speed"). The limit holds for the call only (threadpoolctl)."""
    from momentba_plugin.ba.lm import solve_ba

    with _blas_controller().limit(limits=1, user_api="blas"):
        res = solve_ba(**job)
    return {name: getattr(res, name) for name in OUTPUT_FIELDS}


@functools.lru_cache(maxsize=1)
def _blas_controller():
    """threadpoolctl's view of the BLAS libraries loaded by numpy and scipy (found once: looking
    them up takes about 1 ms, a limit through this controller 0.02 ms)."""
    import scipy.linalg  # noqa: F401  (scipy's own OpenBLAS, loaded before the controller looks)
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


# ---------------------------------------------------------------------------------------- thread
class ThreadWorker:
    """One background thread runs the jobs (GIL-bound: it overlaps with the tracker's torch calls
    only where those release the GIL)."""

    kind = "thread"

    def __init__(self, timeout_s: float = DEFAULT_TIMEOUT_S):
        self.timeout_s = float(timeout_s)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="momentba-ba")
        self._future = None
        self.started_s = 0.0          # thread start-up is negligible
        self.transfer_s = 0.0         # no copies beyond the job's own

    def submit(self, job: dict) -> None:
        if self._future is not None:
            raise SolverError("mapping worker: a job was submitted before the previous result was taken")
        self._future = self._pool.submit(run_solver, job)

    def result(self) -> dict:
        future, self._future = self._future, None
        if future is None:
            raise SolverError("mapping worker: result() without a submitted job")
        try:
            return future.result(timeout=self.timeout_s)
        except FutureTimeout:
            raise SolverError(f"mapping worker (thread): no local BA result within {self.timeout_s:g} s") from None

    def close(self) -> None:
        if self._future is not None:
            self._future.cancel()
            self._future = None
        self._pool.shutdown(wait=True)


# ---------------------------------------------------------------------------------------- process
def _send(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)))
    stream.write(data)
    stream.flush()


def _read_exactly(fd: int, n: int, deadline: float | None) -> bytes:
    """n bytes from file descriptor `fd`; EOFError when it closes, TimeoutError past `deadline`
    (time.monotonic())."""
    chunks, left = [], n
    while left:
        if deadline is not None:
            wait = deadline - time.monotonic()
            if wait <= 0 or not select.select([fd], [], [], wait)[0]:
                raise TimeoutError
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            raise EOFError
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _receive(fd: int, deadline: float | None) -> bytes:
    """One message's pickle (bytes)."""
    (n,) = _HEADER.unpack(_read_exactly(fd, _HEADER.size, deadline))
    return _read_exactly(fd, n, deadline)


def _widen(pipe) -> None:
    """Ask for PIPE_BYTES of capacity (silently kept as it is where the system refuses)."""
    try:
        import fcntl

        fcntl.fcntl(pipe.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except (ImportError, AttributeError, OSError):
        pass


def _stop_process(proc: subprocess.Popen) -> None:
    """Close both pipes (the child exits at the end of its stdin, or when it cannot write an answer
    nobody reads), wait for it; kill it if it does not go within 5 s."""
    for pipe in (proc.stdin, proc.stdout):
        try:
            pipe.close()
        except OSError:
            pass
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class ProcessWorker:
    """A persistent child process solving the jobs (started in the constructor: its imports run
    while the caller initialises its map). ``started_s``: seconds from launch to the child's
    readiness, known after the first result; ``transfer_s``: seconds spent pickling and piping jobs
    and answers (both sides of each, summed)."""

    kind = "process"

    def __init__(self, timeout_s: float = DEFAULT_TIMEOUT_S):
        self.timeout_s = float(timeout_s)
        root = str(Path(__file__).resolve().parents[2])
        env = {**os.environ, **_SINGLE_THREAD,
               "PYTHONPATH": os.pathsep.join([root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
        code = ("import importlib.util as u, sys; s = u.spec_from_file_location('momentba_mapping_worker', sys.argv[1]); "
                "m = u.module_from_spec(s); s.loader.exec_module(m); m.serve()")
        self._launched = time.time()
        self._proc = subprocess.Popen([sys.executable, "-c", code, str(Path(__file__).resolve())], env=env,
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True)
        self._finalizer = weakref.finalize(self, _stop_process, self._proc)
        _widen(self._proc.stdin)
        _widen(self._proc.stdout)
        self._ready = False
        self._busy = False
        self.started_s = None
        self.transfer_s = 0.0

    def _fail(self, what: str) -> SolverError:
        code = self._proc.poll()
        self.close()
        state = f"exited with code {code}" if code is not None else "killed"
        return SolverError(f"mapping worker (process {self._proc.pid}): {what}; worker {state}")

    def _get(self, deadline: float):
        """The next message from the child, unpickled (the unpickling time added to transfer_s)."""
        try:
            data = _receive(self._proc.stdout.fileno(), deadline)
            t0 = time.perf_counter()
            msg = pickle.loads(data)
            self.transfer_s += time.perf_counter() - t0
            return msg
        except TimeoutError:
            raise self._fail(f"no local BA result within {self.timeout_s:g} s") from None
        except (EOFError, OSError, pickle.UnpicklingError) as exc:
            raise self._fail(f"connection lost ({type(exc).__name__})") from None

    def submit(self, job: dict) -> None:
        if self._busy:
            raise SolverError("mapping worker: a job was submitted before the previous result was taken")
        t0 = time.perf_counter()
        try:
            _send(self._proc.stdin, job)
        except (BrokenPipeError, OSError) as exc:
            raise self._fail(f"cannot send the local BA job ({type(exc).__name__})") from None
        self.transfer_s += time.perf_counter() - t0
        self._busy = True

    def result(self) -> dict:
        if not self._busy:
            raise SolverError("mapping worker: result() without a submitted job")
        self._busy = False
        deadline = time.monotonic() + self.timeout_s
        if not self._ready:
            ready_at = self._get(deadline)
            self.started_s = ready_at - self._launched
            self._ready = True
        status, payload, child_transfer_s = self._get(deadline)
        self.transfer_s += child_transfer_s
        if status != "ok":
            raise SolverError(f"local BA in the mapping worker: {payload}")
        return payload

    def close(self) -> None:
        """Stop the child (idempotent)."""
        self._busy = False
        self._finalizer()


def serve() -> None:
    """The child's loop: announce readiness (time.time()), then answer each job with
    ("ok", run_solver(job), seconds spent receiving and unpickling the job) or
    ("error", message, 0.0) until stdin closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    import numpy  # noqa: F401  (imported before readiness is announced)
    from momentba_plugin.ba import lm  # noqa: F401

    out = sys.stdout.buffer
    fd = sys.stdin.fileno()
    try:
        _send(out, time.time())
        while True:
            try:
                data = _receive(fd, None)
            except EOFError:
                return
            t0 = time.perf_counter()  # the wait for the job is over once its bytes are here
            job = pickle.loads(data)
            t_in = time.perf_counter() - t0
            try:
                answer = ("ok", run_solver(job), t_in)
            except Exception as exc:  # noqa: BLE001  (any failure goes back to the parent as a message)
                answer = ("error", f"{type(exc).__name__}: {exc}", 0.0)
            _send(out, answer)
    except (BrokenPipeError, ConnectionResetError):
        return  # the parent closed the pipes: stop


WORKERS = {"process": ProcessWorker, "thread": ThreadWorker}


def make_worker(kind: str, timeout_s: float = DEFAULT_TIMEOUT_S):
    """A worker by name ("process" or "thread")."""
    if kind not in WORKERS:
        raise SolverError(f"mapping worker: kind must be one of {', '.join(WORKERS)}, got {kind!r}")
    return WORKERS[kind](timeout_s)
