"""Where the jobs of an experiment run: in this process, in a local process pool (the default), or on
a Ray cluster (optional extra ``[distributed]``). Every backend runs the same `run_job`, so it gives
the same rows; each reuses finished run folders the same way (resumable). A progress bar counts
jobs (off when not a TTY or quiet).

Ray: ``address=None`` starts a local Ray with `workers` CPUs (all cores when None) and shuts it down
after; an address (``HOST:6379``, ``auto``) joins an existing cluster, whose nodes must see the
dataset and output folders under the same paths. A Ray already initialised by the caller is used
as it is and left running.
"""
from __future__ import annotations

import logging
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context

from momentba_plugin.errors import ConfigError
from momentba_plugin.evaluation.jobs import run_job, worker_init

BACKENDS = ("pool", "ray")
log = logging.getLogger(__name__)


def _progress(jobs, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=len(jobs), disable=quiet or not sys.stderr.isatty(), unit="run", desc="momentba eval")


def _sequential(jobs, sequences, force, bar) -> list:
    """The jobs in this process; a run stopped by SIGTERM or Ctrl-C (status 'interrupted') ends the
    experiment there: the rows so far are returned and the later jobs are not started."""
    rows = []
    for job in jobs:
        bar.set_postfix_str(f"{job.sequence.name} {job.method} r{job.repeat}")
        rows.append(run_job(job, sequences.get(job.sequence.path), force))
        bar.update()
        if rows[-1]["status"] == "interrupted":
            log.warning("%s interrupted: %d of %d jobs not started", job.run_dir, len(jobs) - len(rows), len(jobs))
            break
    return rows


def _pool(jobs, workers, force, bar) -> list:
    rows = [None] * len(jobs)
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=get_context("spawn"),
                             initializer=worker_init) as pool:
        futures = {pool.submit(run_job, job, None, force): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            rows[futures[fut]] = fut.result()
            bar.update()
    return rows


def _ray_task(job, force: bool) -> dict:
    """A Ray task: one job with one torch / OpenCV thread (Ray gives it one CPU)."""
    worker_init()
    return run_job(job, None, force)


def _ray(jobs, workers, address, force, bar) -> list:
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray: Ray is not installed; install the extra: "
                          "pip install 'momentba[distributed]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                 logging_level=logging.WARNING, configure_logging=False)
    try:
        task = ray.remote(num_cpus=1)(_ray_task)
        index = {task.remote(job, force): i for i, job in enumerate(jobs)}
        rows, pending = [None] * len(jobs), list(index)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    rows[index[ref]] = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    raise exc.as_instanceof_cause() from None
                bar.update()
        return rows
    finally:
        if started:
            ray.shutdown()


def run_jobs(jobs, sequences=None, *, backend: str = "pool", workers: int | None = None, address=None,
             force: bool = False, quiet: bool = False) -> list:
    """The rows of `jobs` in their order. backend 'pool': `workers` > 1 spawned processes (each with
    one torch / OpenCV thread), else this process, reusing the loaded `sequences` ({path: Sequence};
    an interrupted run ends the list there); 'ray': Ray tasks (see the module docstring)."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
        raise ConfigError(f"--workers: expected an integer >= 1, got {workers!r}")
    if address is not None and backend != "ray":
        raise ConfigError("--address: only with --backend ray")
    if not jobs:
        return []
    bar = _progress(jobs, quiet)
    try:
        if backend == "ray":
            return _ray(jobs, workers, address, force, bar)
        if (workers or 1) == 1:
            return _sequential(jobs, sequences or {}, force, bar)
        return _pool(jobs, workers, force, bar)
    finally:
        bar.close()
