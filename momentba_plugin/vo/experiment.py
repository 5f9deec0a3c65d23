"""Experiments: sequences x front-ends x covariance modes, each run with `run_sequence` and scored
with `evaluate_run` (RPE after Sim(3) alignment; r_rel deg/frame, t_rel m/frame).

An experiment file is YAML with these keys (all but ``sequences`` optional)::

    sequences:                 # list of {path, name?} or plain paths; path: dataset folder or
                               # synthetic:SCENE[:frames[:seed]]; name (default: the folder's name) for tables
      - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
      - {path: "synthetic:hospital:60:0"}
    frontends: [ncc, learned]  # default [ncc]; orb runs once (its covariance model is fixed: "octave")
    covariances: [constant, anisotropic]   # default [constant, anisotropic]
    vo_config: default.yaml    # VO config applied to every run (default: built-in defaults)
    max_frames: null           # process at most N frames of each sequence (null: all)
    delta: 1                   # RPE frame distance

Relative paths (sequences, vo_config) are taken from the experiment file's folder; ``$VAR`` and
``~`` are expanded. An unknown key or a bad value is a ConfigError naming the file and the key.

Runs go to ``OUT/<sequence>/<frontend>_<covariance>/`` (trajectory.txt, keyframes.txt, run.json,
written incrementally by `run_sequence`). A run folder whose run.json says "finished" with the
same VO settings and max_frames is scored again without re-running (unless ``force``).
"""
from __future__ import annotations

import json
import logging
import os
import re
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

from momentba_plugin.errors import ConfigError
from momentba_plugin.vo.config import COVARIANCES, FRONTENDS, VOConfig, config_from_dict, load_config

log = logging.getLogger(__name__)

KEYS = ("sequences", "frontends", "covariances", "vo_config", "max_frames", "delta")
SEQUENCE_KEYS = ("path", "name")
#: the covariance label of the orb front-end (per-octave sigma², not a covariance mode)
ORB_COVARIANCE = "octave"


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of an experiment: `path` as `load_sequence` takes it, `name` for tables."""

    path: str
    name: str

    @property
    def folder(self) -> str:
        """The run folder's name: `name` with anything but letters, digits, '.', '-' as '_'."""
        return re.sub(r"[^A-Za-z0-9.\-]+", "_", self.name).strip("_")


@dataclass
class Experiment:
    sequences: list
    frontends: tuple = ("ncc",)
    covariances: tuple = ("constant", "anisotropic")
    vo_config: VOConfig = field(default_factory=VOConfig)
    vo_config_file: str | None = None
    max_frames: int | None = None
    delta: int = 1
    source: str = "<dict>"


@dataclass(frozen=True)
class Job:
    """One run: a sequence with one front-end and covariance mode, into `run_dir`."""

    sequence: SequenceSpec
    frontend: str
    covariance: str
    config: VOConfig
    run_dir: str
    max_frames: int | None
    delta: int


def _resolve(path: str, base: Path | None) -> str:
    """`path` with $VARS and ~ expanded, relative to `base` (synthetic specs unchanged)."""
    if path.startswith("synthetic:"):
        return path
    p = Path(os.path.expanduser(os.path.expandvars(path)))
    return str(p if p.is_absolute() or base is None else (base / p).resolve())


def _names(value, key: str, allowed, source: str) -> tuple:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{source}: key '{key}' expects a non-empty list of names, got {value!r}")
    bad = [v for v in value if v not in allowed]
    if bad:
        raise ConfigError(f"{source}: key '{key}': unknown {', '.join(map(repr, bad))}; known: {', '.join(allowed)}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{source}: key '{key}' lists a name twice: {value!r}")
    return tuple(value)


def _sequences(value, source: str, base: Path | None) -> list:
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{source}: key 'sequences' expects a non-empty list, got {value!r}")
    specs = []
    for i, item in enumerate(value):
        key = f"sequences[{i}]"
        if isinstance(item, str):
            item = {"path": item}
        if not isinstance(item, dict):
            raise ConfigError(f"{source}: key '{key}' expects a path or a mapping {{path, name}}, got {item!r}")
        unknown = sorted(set(item) - set(SEQUENCE_KEYS))
        if unknown:
            raise ConfigError(f"{source}: unknown key '{key}.{unknown[0]}'; known: {', '.join(SEQUENCE_KEYS)}")
        path, name = item.get("path"), item.get("name")
        if not isinstance(path, str) or not path:
            raise ConfigError(f"{source}: key '{key}.path' expects a path or synthetic spec, got {path!r}")
        if name is not None and (not isinstance(name, str) or not name.strip()):
            raise ConfigError(f"{source}: key '{key}.name' expects a non-empty string, got {name!r}")
        specs.append(SequenceSpec(_resolve(path, base), name or Path(path.rstrip("/")).name or path))
    folders = [s.folder for s in specs]
    dup = sorted({f for f in folders if folders.count(f) > 1})
    if dup:
        raise ConfigError(f"{source}: key 'sequences': two sequences share the folder name {dup[0]!r}; "
                          f"give them distinct 'name's")
    return specs


def _optional_int(data: dict, key: str, minimum: int, source: str, default):
    value = data.get(key, default)
    if value is None and default is None:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ConfigError(f"{source}: key '{key}' expects an integer >= {minimum}"
                          f"{' or null' if default is None else ''}, got {value!r}")
    return value


def experiment_from_dict(data, source: str = "<dict>", base_dir=None) -> Experiment:
    """Experiment from the mapping of an experiment file (see the module docstring); relative
    paths are taken from `base_dir` (None: the current folder)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping with keys {', '.join(KEYS)}, got {type(data).__name__}")
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown key '{unknown[0]}'; known keys: {', '.join(KEYS)}")
    if "sequences" not in data:
        raise ConfigError(f"{source}: key 'sequences' is required")
    base = Path(base_dir) if base_dir is not None else None
    exp = Experiment(sequences=_sequences(data["sequences"], source, base), source=source)
    if "frontends" in data:
        exp.frontends = _names(data["frontends"], "frontends", FRONTENDS, source)
    if "covariances" in data:
        exp.covariances = _names(data["covariances"], "covariances", COVARIANCES, source)
    vo = data.get("vo_config")
    if isinstance(vo, str):
        exp.vo_config_file = _resolve(vo, base)
        exp.vo_config = load_config(exp.vo_config_file)
    elif isinstance(vo, dict):
        exp.vo_config = config_from_dict(vo, f"{source}: vo_config")
    elif vo is not None:
        raise ConfigError(f"{source}: key 'vo_config' expects a YAML file path or a mapping, got {vo!r}")
    exp.max_frames = _optional_int(data, "max_frames", 1, source, None)
    exp.delta = _optional_int(data, "delta", 1, source, 1)
    return exp


def load_experiment(path) -> Experiment:
    """Experiment from a YAML file; relative paths in it are taken from the file's folder."""
    from momentba_plugin.yamlfile import read_yaml

    p = Path(path)
    return experiment_from_dict(read_yaml(p, "experiment file"), str(p), p.resolve().parent)


def plan_jobs(exp: Experiment, out) -> list:
    """The runs of `exp`, sequence-major; orb runs once per sequence."""
    jobs = []
    for seq in exp.sequences:
        for fe in exp.frontends:
            for cov in (exp.covariances[:1] if fe == "orb" else exp.covariances):
                label = ORB_COVARIANCE if fe == "orb" else cov
                jobs.append(Job(seq, fe, label, exp.vo_config.with_frontend(fe, cov),
                                str(Path(out) / seq.folder / f"{fe}_{label}"), exp.max_frames, exp.delta))
    return jobs


def is_finished(job: Job) -> bool:
    """Whether `job.run_dir` holds a finished run with the job's VO settings and max_frames."""
    path = Path(job.run_dir) / "run.json"
    if not path.is_file() or not (Path(job.run_dir) / "trajectory.txt").is_file():
        return False
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    settings = data.get("settings", {})
    return (data.get("status") == "finished" and settings.get("config") == job.config.to_dict()
            and settings.get("max_frames") == job.max_frames)


def run_job(job: Job, sequence=None, force: bool = False) -> dict:
    """Run (unless finished and not `force`) and score one job; returns its results row."""
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.evaluation import evaluate_run
    from momentba_plugin.vo.runner import run_sequence

    sequence = sequence if sequence is not None else load_sequence(job.sequence.path)
    reused = not force and is_finished(job)
    if reused:
        log.info("%s: finished run found, not re-run", job.run_dir)
        status = "finished"
    else:
        settings = {"sequence": job.sequence.path, "format": sequence.format, "frontend": job.frontend,
                    "covariance": job.covariance, "max_frames": job.max_frames}
        status = run_sequence(sequence, job.run_dir, job.config, max_frames=job.max_frames, quiet=True,
                              settings=settings)["status"]
    return {"sequence": job.sequence.name, "path": job.sequence.path, "frontend": job.frontend,
            "covariance": job.covariance, "run_dir": job.run_dir, "status": status, "reused": reused,
            "delta": job.delta, **evaluate_run(sequence, job.run_dir, delta=job.delta)}


def _worker_init() -> None:
    """One thread per worker process: N workers share the cores instead of oversubscribing them."""
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def run_experiment(exp: Experiment, out, *, workers: int = 1, force: bool = False, quiet: bool = False) -> list:
    """Run every job of `exp` into `out` and return the results rows in plan order. Every sequence
    is loaded first, so a missing one is a DatasetError before any run starts. workers > 1 runs
    jobs in that many processes (spawned; each with one torch / OpenCV thread)."""
    from tqdm import tqdm

    from momentba_plugin.io import load_sequence

    if not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"--workers: expected an integer >= 1, got {workers!r}")
    sequences = {s.path: load_sequence(s.path) for s in exp.sequences}
    jobs = plan_jobs(exp, out)
    show = not quiet and sys.stderr.isatty()
    bar = tqdm(total=len(jobs), disable=not show, unit="run", desc="momentba eval")
    rows = [None] * len(jobs)
    try:
        if workers == 1:
            for i, job in enumerate(jobs):
                bar.set_postfix_str(f"{job.sequence.name} {job.frontend} {job.covariance}")
                rows[i] = run_job(job, sequences[job.sequence.path], force)
                bar.update()
        else:
            with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=get_context("spawn"),
                                     initializer=_worker_init) as pool:
                futures = {pool.submit(run_job, job, None, force): i for i, job in enumerate(jobs)}
                for fut in as_completed(futures):
                    rows[futures[fut]] = fut.result()
                    bar.update()
    finally:
        bar.close()
    return rows


def anisotropic_change(rows) -> list:
    """Relative r_rel change anisotropic vs constant, (aniso - const) / const, per sequence and
    front-end where both were scored: [{sequence, frontend, constant, anisotropic, change}]."""
    by = {(r["sequence"], r["frontend"], r["covariance"]): r["r_rel"] for r in rows}
    out = []
    for (seq, fe, cov), const in by.items():
        aniso = by.get((seq, fe, "anisotropic"))
        if cov == "constant" and const and aniso is not None:
            out.append({"sequence": seq, "frontend": fe, "constant": const, "anisotropic": aniso,
                        "change": (aniso - const) / const})
    return out


def suite_means(rows) -> list:
    """Per front-end, the mean r_rel (deg/frame) and t_rel (m/frame) of each covariance mode over the
    sequences that every mode of that front-end scored (so the modes are compared on the same runs),
    and the anisotropic-vs-constant change of those means: [{frontend, covariance, sequences, r_rel,
    t_rel, frames_tracked, frames_total}] plus, per front-end with both modes, a row with covariance
    'anisotropic vs constant' holding the relative r_rel change in r_rel."""
    out = []
    for fe in dict.fromkeys(r["frontend"] for r in rows):
        mine = [r for r in rows if r["frontend"] == fe]
        modes = list(dict.fromkeys(r["covariance"] for r in mine))
        scored = {m: {r["sequence"]: r for r in mine if r["covariance"] == m and r["r_rel"] is not None} for m in modes}
        common = [s for s in dict.fromkeys(r["sequence"] for r in mine) if all(s in scored[m] for m in modes)]
        if len(common) < 2:
            continue
        means = {}
        for m in modes:
            runs = [scored[m][s] for s in common]
            means[m] = sum(r["r_rel"] for r in runs) / len(runs)
            out.append({"frontend": fe, "covariance": m, "sequences": len(common), "r_rel": means[m],
                        "t_rel": sum(r["t_rel"] for r in runs) / len(runs),
                        "frames_tracked": sum(r["frames_tracked"] for r in runs),
                        "frames_total": sum(r["frames_total"] for r in runs)})
        if "constant" in means and "anisotropic" in means and means["constant"]:
            out.append({"frontend": fe, "covariance": "anisotropic vs constant", "sequences": len(common),
                        "r_rel": (means["anisotropic"] - means["constant"]) / means["constant"]})
    return out


def _cell(r) -> str:
    if r is None:
        return "–"
    tracked = f"{r['frames_tracked']}/{r['frames_total']}"
    if r["r_rel"] is None:
        return f"– / – ({tracked})"
    return f"{r['r_rel']:.4f} / {r['t_rel']:.5f} ({tracked})"


def markdown_table(rows) -> str:
    """Paper layout: a row per sequence, a column per (front-end, covariance); cells
    'r_rel deg/frame / t_rel m/frame (frames tracked/total)'; then the anisotropic-vs-constant
    r_rel changes."""
    columns = list(dict.fromkeys((r["frontend"], r["covariance"]) for r in rows))
    cells = {(r["sequence"], r["frontend"], r["covariance"]): r for r in rows}
    lines = ["| sequence | " + " | ".join(f"{fe} {cov}" for fe, cov in columns) + " |",
             "| --- |" + " --- |" * len(columns)]
    for seq in dict.fromkeys(r["sequence"] for r in rows):
        lines.append(f"| {seq} | " + " | ".join(_cell(cells.get((seq, *c))) for c in columns) + " |")
    delta = sorted({r["delta"] for r in rows})
    lines += ["", f"Cells: r_rel (deg/frame) / t_rel (m/frame) (frames tracked); RPE delta "
                  f"{', '.join(map(str, delta))}, Sim(3) aligned, mean over the tracked frames."]
    means = suite_means(rows)
    if means:
        lines += ["", "Means over the sequences that every covariance mode of a front-end scored:", "",
                  "| front-end | covariance | sequences | mean r_rel (deg/frame) | mean t_rel (m/frame) | frames tracked |",
                  "| --- | --- | ---: | ---: | ---: | ---: |"]
        for m in means:
            if "t_rel" in m:
                lines.append(f"| {m['frontend']} | {m['covariance']} | {m['sequences']} | {m['r_rel']:.4f} | "
                             f"{m['t_rel']:.5f} | {m['frames_tracked']}/{m['frames_total']} |")
            else:
                lines.append(f"| {m['frontend']} | {m['covariance']} | {m['sequences']} | {100 * m['r_rel']:+.1f} % | | |")
    changes = anisotropic_change(rows)
    if changes:
        lines += ["", "r_rel anisotropic vs constant: " + "; ".join(
            f"{c['sequence']} {c['frontend']} {100 * c['change']:+.1f} %" for c in changes)]
    return "\n".join(lines)


def write_results(rows, out, source: str | None = None) -> str:
    """OUT/results.json ({experiment, rows, anisotropic_vs_constant, means}) and OUT/results.md; returns
    the markdown."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows)
    (out / "results.md").write_text(table + "\n")
    (out / "results.json").write_text(json.dumps(
        {"experiment": source, "rows": rows, "anisotropic_vs_constant": anisotropic_change(rows),
         "means": suite_means(rows)},
        indent=1, default=float))
    return table
