"""An experiment from plan to rows: the present sequences are loaded (a malformed one is a
DatasetError before any run starts; a missing one is listed and skipped), the job matrix planned and
run on a backend. `job_matrix` is what ``--dry-run`` prints.
"""
from __future__ import annotations

import logging

from momentba_plugin.errors import DatasetError
from momentba_plugin.evaluation.backends import run_jobs
from momentba_plugin.evaluation.experiment import Experiment, plan_jobs
from momentba_plugin.evaluation.jobs import is_finished

log = logging.getLogger(__name__)


def _check_present(exp: Experiment) -> None:
    for s in exp.missing:
        log.warning("%s: sequence %r not found at %s: skipped", exp.source, s.name, s.path)
    if not exp.present:
        raise DatasetError(f"{exp.source}: none of the {len(exp.sequences)} sequences exists "
                           f"(first: {exp.sequences[0].path}); check 'root' or --root")


def run_experiment(exp: Experiment, out, *, backend: str = "pool", workers: int | None = None, address=None,
                   force: bool = False, quiet: bool = False) -> list:
    """Run every job of `exp`'s present sequences into `out`; the results rows in plan order
    (`jobs.run_job`)."""
    from momentba_plugin.io import load_sequence

    _check_present(exp)
    sequences = {s.path: load_sequence(s.path) for s in exp.present}
    return run_jobs(plan_jobs(exp, out, exp.present), sequences, backend=backend, workers=workers,
                    address=address, force=force, quiet=quiet)


def job_matrix(exp: Experiment, out) -> str:
    """The jobs of `exp` as a Markdown table (sequence, method, repeat, seed, run folder, state:
    'run', 'reuse' (a finished run folder with the same settings) or 'skip: sequence missing')."""
    lines = ["| sequence | method | repeat | seed | run folder | state |", "| --- | --- | ---: | ---: | --- | --- |"]
    jobs = plan_jobs(exp, out)
    for j in jobs:
        state = "skip: sequence missing" if j.sequence.missing else ("reuse" if is_finished(j) else "run")
        lines.append(f"| {j.sequence.name} | {j.method} | {j.repeat} | {j.seed} | {j.run_dir} | {state} |")
    todo = sum(not j.sequence.missing and not is_finished(j) for j in jobs)
    lines += ["", f"{len(jobs)} jobs over {len(exp.sequences)} sequences ({len(exp.missing)} missing); "
                  f"{todo} to run."]
    for s in exp.missing:
        lines.append(f"missing: {s.name} ({s.path})")
    return "\n".join(lines)
