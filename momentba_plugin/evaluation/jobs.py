"""One job of an experiment: run it (unless a finished run folder with its settings exists) and
score it; the result is one long-form row.

A row holds: sequence (the path or synthetic spec), sequence_name, method (table row label),
frontend, covariance, repeat, seed, run_dir, status ("finished", "interrupted", "failed"), reused,
delta, and `evaluate_run`'s frames_total, frames_tracked, tracked_fraction, fps, t_rel (m/frame),
r_rel (deg/frame), ate (m), pairs.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

from momentba_plugin.evaluation.experiment import Job

log = logging.getLogger(__name__)


def job_settings(job: Job, sequence_format: str) -> dict:
    """What run.json's ``settings`` records of `job` (besides the VO config)."""
    settings = {"sequence": job.sequence.path, "format": sequence_format, "frontend": job.frontend,
                "covariance": job.covariance, "max_frames": job.max_frames, "repeat": job.repeat,
                "seed": job.seed}
    if job.is_reference:
        settings["reference"] = job.covariance
    return settings


def is_finished(job: Job) -> bool:
    """Whether `job.run_dir` holds a finished run with the job's settings (VO config, max_frames;
    a reference's variant)."""
    path = Path(job.run_dir) / "run.json"
    if not path.is_file() or not (Path(job.run_dir) / "trajectory.txt").is_file():
        return False
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    settings = data.get("settings", {})
    if data.get("status") != "finished" or settings.get("max_frames") != job.max_frames:
        return False
    if job.is_reference:
        return settings.get("reference") == job.covariance
    return settings.get("config") == job.config.to_dict()


def run_job(job: Job, sequence=None, force: bool = False) -> dict:
    """Run (unless finished and not `force`) and score one job; returns its results row."""
    from momentba_plugin.evaluation.reference import run_reference
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.evaluation import evaluate_run
    from momentba_plugin.vo.runner import run_sequence

    sequence = sequence if sequence is not None else load_sequence(job.sequence.path)
    reused = not force and is_finished(job)
    if reused:
        log.info("%s: finished run found, not re-run", job.run_dir)
        status = "finished"
    elif job.is_reference:
        status = run_reference(sequence, job.run_dir, job.covariance, max_frames=job.max_frames,
                               settings=job_settings(job, sequence.format))["status"]
    else:
        status = run_sequence(sequence, job.run_dir, job.config, max_frames=job.max_frames, quiet=True,
                              settings=job_settings(job, sequence.format))["status"]
    return {"sequence": job.sequence.path, "sequence_name": job.sequence.name, "method": job.method,
            "frontend": job.frontend, "covariance": job.covariance, "repeat": job.repeat, "seed": job.seed,
            "run_dir": job.run_dir, "status": status, "reused": reused, "delta": job.delta,
            **evaluate_run(sequence, job.run_dir, delta=job.delta)}


def worker_init() -> None:
    """One thread per worker process: N workers share the cores instead of oversubscribing them
    (torch, OpenCV, and the VO's frames prepared in line, vo/frame_source.py)."""
    import cv2
    import torch

    from momentba_plugin.vo.frame_source import prepare_in_line_here

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    prepare_in_line_here()
