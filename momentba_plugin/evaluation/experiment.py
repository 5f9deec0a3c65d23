"""Experiment files: which sequences, front-ends, covariance modes, references and repeats make up
an evaluation, and the job matrix they expand to.

An experiment file is YAML with these keys (all but ``sequences`` optional)::

    root: $EUROC_ROOT          # folder relative sequence paths are taken from (default: this file's
                               # folder); $VARS and ~ expanded; `momentba eval --root DIR` overrides it
    sequences:                 # list of plain paths, {path, name?} or {glob, name?}
      - {path: MH_01_easy, name: MH01}          # a dataset folder (relative: under root)
      - {path: "synthetic:hospital:60:0"}       # or synthetic:SCENE[:frames[:seed]]
      - {glob: "*/Hard/P0??", name: "{0} {2}"}  # every folder under root matching; name: a format
                                                # of the match's path parts ({0} = first folder)
    frontends: [ncc, learned]  # default [ncc]; orb runs once (its covariance model is fixed: "octave")
    covariances: [constant, anisotropic]   # default [constant, anisotropic]
    references: [opencv]       # outside references: opencv (two-view VO, unit steps) and
                               # opencv_gt_scale (each step's length from the ground truth); default []
    vo_config: default.yaml    # VO config applied to every run (default: built-in defaults)
    max_frames: null           # process at most N frames of each sequence (null: all)
    delta: 1                   # RPE frame distance
    repeats: 1                 # runs per cell, repeat k with RANSAC seed = vo_config's seed + k
                               # (initializer.ransac_seed); references run once (deterministic)
    min_tracked_fraction: 0.9  # a run tracking fewer frames is marked and left out of averages
    tables: [paper]            # paper (methods x sequences, t_rel and r_rel each, Avg) and/or
                               # ablation (one table per statistic, sequences as columns)
    rotation_unit: deg         # r_rel in deg/frame (the paper's) or rad/frame

Relative paths (vo_config, root) are taken from the experiment file's folder; sequence paths from
`root`. An unknown key or a bad value is a ConfigError naming the file and the key. A sequence
folder that does not exist is *missing*: `momentba eval` lists it and skips its runs.

Runs go to ``OUT/<sequence>/<frontend>_<covariance>/`` for repeat 0 and
``OUT/<sequence>/<frontend>_<covariance>_r<k>/`` for repeat k >= 1 (trajectory.txt, keyframes.txt,
run.json, written as they go by `run_sequence`).
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.vo.config import COVARIANCES, FRONTENDS, VOConfig, config_from_dict, load_config

KEYS = ("root", "sequences", "frontends", "covariances", "references", "vo_config", "max_frames", "delta",
        "repeats", "min_tracked_fraction", "tables", "rotation_unit")
SEQUENCE_KEYS = ("path", "glob", "name")
#: the covariance label of the orb front-end (per-octave sigma², not a covariance mode)
ORB_COVARIANCE = "octave"
#: outside references -> (covariance label in rows, method label in tables)
REFERENCES = {"opencv": ("unit-steps", "OpenCV two-view"),
              "opencv_gt_scale": ("gt-scale", "OpenCV two-view (GT step length)")}
REFERENCE_FRONTEND = "opencv"
TABLES = ("paper", "ablation")
ROTATION_UNITS = ("deg", "rad")
DEFAULT_MIN_TRACKED_FRACTION = 0.9


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of an experiment: `path` as `load_sequence` takes it, `name` for tables."""

    path: str
    name: str

    @property
    def folder(self) -> str:
        """The run folder's name: `name` with anything but letters, digits, '.', '-' as '_'."""
        return re.sub(r"[^A-Za-z0-9.\-]+", "_", self.name).strip("_")

    @property
    def missing(self) -> bool:
        """True when the sequence is a dataset path that does not exist."""
        return not self.path.startswith("synthetic:") and not Path(self.path).exists()


@dataclass
class Experiment:
    sequences: list
    frontends: tuple = ("ncc",)
    covariances: tuple = ("constant", "anisotropic")
    references: tuple = ()
    vo_config: VOConfig = field(default_factory=VOConfig)
    vo_config_file: str | None = None
    max_frames: int | None = None
    delta: int = 1
    repeats: int = 1
    min_tracked_fraction: float = DEFAULT_MIN_TRACKED_FRACTION
    tables: tuple = ("paper",)
    rotation_unit: str = "deg"
    root: str | None = None
    source: str = "<dict>"

    @property
    def present(self) -> list:
        """The sequences whose folders exist (synthetic specs always)."""
        return [s for s in self.sequences if not s.missing]

    @property
    def missing(self) -> list:
        """The sequences whose folders do not exist (listed and skipped by `momentba eval`)."""
        return [s for s in self.sequences if s.missing]


@dataclass(frozen=True)
class Job:
    """One run: a sequence with one method (front-end and covariance mode, or an outside reference)
    and one repeat (RANSAC seed `seed`), into `run_dir`."""

    sequence: SequenceSpec
    frontend: str
    covariance: str
    method: str
    config: VOConfig
    run_dir: str
    max_frames: int | None
    delta: int
    repeat: int = 0
    seed: int = 0

    @property
    def is_reference(self) -> bool:
        return self.frontend == REFERENCE_FRONTEND


def method_label(frontend: str, covariance: str) -> str:
    """The table row of a front-end and covariance mode ('ncc anisotropic', 'orb', ...)."""
    if frontend == REFERENCE_FRONTEND:
        return next(label for cov, label in REFERENCES.values() if cov == covariance)
    return frontend if covariance == ORB_COVARIANCE else f"{frontend} {covariance}"


def _expand(path: str, base: Path | None) -> Path:
    p = Path(os.path.expanduser(os.path.expandvars(path)))
    return p if p.is_absolute() or base is None else base / p


def _resolve(path: str, base: Path | None) -> str:
    """`path` with $VARS and ~ expanded, relative to `base` (synthetic specs unchanged)."""
    if path.startswith("synthetic:"):
        return path
    return str(_expand(path, base).resolve())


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


def _glob_specs(pattern: str, name, root: Path | None, key: str, source: str) -> list:
    """Specs of the folders under `root` matching `pattern`, sorted; `name` formats the match's path
    parts ({0}, {1}, ...; default: the parts joined by ' '). No match: one missing spec."""
    if root is None:
        raise ConfigError(f"{source}: key '{key}.glob' needs a 'root' (key or --root) to search under")
    matches = sorted(p for p in root.glob(pattern) if p.is_dir())
    if not matches:
        return [SequenceSpec(str(root / pattern), pattern)]
    specs = []
    for m in matches:
        parts = m.relative_to(root).parts
        try:
            label = name.format(*parts) if name else " ".join(parts)
        except (IndexError, KeyError, ValueError) as exc:
            raise ConfigError(f"{source}: key '{key}.name' {name!r} does not format the path parts "
                              f"{list(parts)} of {m}: {exc}") from None
        specs.append(SequenceSpec(str(m.resolve()), label))
    return specs


def _sequences(value, source: str, root: Path | None) -> list:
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
        if ("path" in item) == ("glob" in item):
            raise ConfigError(f"{source}: key '{key}' needs exactly one of 'path' and 'glob', got {item!r}")
        name = item.get("name")
        if name is not None and (not isinstance(name, str) or not name.strip()):
            raise ConfigError(f"{source}: key '{key}.name' expects a non-empty string, got {name!r}")
        if "glob" in item:
            pattern = item["glob"]
            if not isinstance(pattern, str) or not pattern or Path(pattern).is_absolute():
                raise ConfigError(f"{source}: key '{key}.glob' expects a relative glob pattern, got {pattern!r}")
            specs += _glob_specs(pattern, name, root, key, source)
            continue
        path = item["path"]
        if not isinstance(path, str) or not path:
            raise ConfigError(f"{source}: key '{key}.path' expects a path or synthetic spec, got {path!r}")
        specs.append(SequenceSpec(_resolve(path, root), name or Path(path.rstrip("/")).name or path))
    folders = [s.folder for s in specs]
    dup = sorted({f for f in folders if folders.count(f) > 1})
    if dup:
        raise ConfigError(f"{source}: key 'sequences': two sequences share the folder name {dup[0]!r}; "
                          f"give them distinct 'name's")
    return specs


def _root(data: dict, override, source: str, base: Path | None) -> Path | None:
    """The folder sequence paths are taken from: --root, else the 'root' key, else `base`."""
    if override is not None:
        root = _expand(str(override), Path.cwd())
        what = f"--root {override}"
    elif "root" in data:
        value = data["root"]
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{source}: key 'root' expects a folder path, got {value!r}")
        unset = re.findall(r"\$\{?([A-Za-z_][A-Za-z0-9_]*)", os.path.expandvars(value))
        if unset:
            raise ConfigError(f"{source}: key 'root' {value!r}: environment variable {unset[0]} is not set; "
                              f"set it to the dataset folder or pass --root DIR")
        root = _expand(value, base)
        what = f"{source}: key 'root' {value!r}"
    else:
        return base
    if not root.is_dir():
        raise DatasetError(f"{what}: dataset root {root} is not a folder")
    return root.resolve()


def _optional_int(data: dict, key: str, minimum: int, source: str, default):
    value = data.get(key, default)
    if value is None and default is None:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ConfigError(f"{source}: key '{key}' expects an integer >= {minimum}"
                          f"{' or null' if default is None else ''}, got {value!r}")
    return value


def _fraction(data: dict, key: str, source: str, default: float) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0 \
            or not math.isfinite(value):
        raise ConfigError(f"{source}: key '{key}' expects a number in [0, 1], got {value!r}")
    return float(value)


def experiment_from_dict(data, source: str = "<dict>", base_dir=None, root=None) -> Experiment:
    """Experiment from the mapping of an experiment file (see the module docstring); relative
    paths are taken from `base_dir` (None: the current folder), sequence paths from `root`
    (overrides the 'root' key) or the 'root' key."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping with keys {', '.join(KEYS)}, got {type(data).__name__}")
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown key '{unknown[0]}'; known keys: {', '.join(KEYS)}")
    if "sequences" not in data:
        raise ConfigError(f"{source}: key 'sequences' is required")
    base = Path(base_dir) if base_dir is not None else None
    seq_root = _root(data, root, source, base)
    exp = Experiment(sequences=_sequences(data["sequences"], source, seq_root), source=source,
                     root=str(seq_root) if seq_root is not None and seq_root != base else None)
    if "frontends" in data:
        exp.frontends = _names(data["frontends"], "frontends", FRONTENDS, source)
    if "covariances" in data:
        exp.covariances = _names(data["covariances"], "covariances", COVARIANCES, source)
    if data.get("references") not in (None, []):
        exp.references = _names(data["references"], "references", tuple(REFERENCES), source)
    if "tables" in data:
        exp.tables = _names(data["tables"], "tables", TABLES, source)
    if "rotation_unit" in data:
        unit = data["rotation_unit"]
        if unit not in ROTATION_UNITS:
            raise ConfigError(f"{source}: key 'rotation_unit' expects one of {', '.join(ROTATION_UNITS)}, got {unit!r}")
        exp.rotation_unit = unit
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
    exp.repeats = _optional_int(data, "repeats", 1, source, 1)
    exp.min_tracked_fraction = _fraction(data, "min_tracked_fraction", source, DEFAULT_MIN_TRACKED_FRACTION)
    return exp


def load_experiment(path, root=None) -> Experiment:
    """Experiment from a YAML file; relative paths in it are taken from the file's folder, sequence
    paths from `root` (a `--root` override) or the file's 'root' key."""
    from momentba_plugin.yamlfile import read_yaml

    p = Path(path)
    return experiment_from_dict(read_yaml(p, "experiment file"), str(p), p.resolve().parent, root=root)


def _seeded(config: VOConfig, repeat: int) -> VOConfig:
    """`config` with the initialisation's RANSAC seed moved on by `repeat` (repeat 0: unchanged)."""
    if repeat == 0:
        return config
    return replace(config, initializer=replace(config.initializer,
                                               ransac_seed=config.initializer.ransac_seed + repeat))


def _run_dir(out, seq: SequenceSpec, frontend: str, covariance: str, repeat: int) -> str:
    suffix = f"_r{repeat}" if repeat else ""
    return str(Path(out) / seq.folder / f"{frontend}_{covariance}{suffix}")


def plan_jobs(exp: Experiment, out, sequences=None) -> list:
    """The runs of `exp` (of `sequences`, default all), sequence-major, then method, then repeat;
    orb runs once per sequence and repeat; a reference once per sequence (OpenCV's RANSAC seeds
    itself, so its repeats would be identical)."""
    jobs = []
    for seq in exp.sequences if sequences is None else sequences:
        methods = [(fe, ORB_COVARIANCE if fe == "orb" else cov, exp.vo_config.with_frontend(fe, cov))
                   for fe in exp.frontends for cov in (exp.covariances[:1] if fe == "orb" else exp.covariances)]
        methods += [(REFERENCE_FRONTEND, REFERENCES[r][0], exp.vo_config) for r in exp.references]
        for fe, cov, config in methods:
            for k in range(1 if fe == REFERENCE_FRONTEND else exp.repeats):  # the reference is deterministic
                cfg = _seeded(config, k)
                jobs.append(Job(seq, fe, cov, method_label(fe, cov), cfg, _run_dir(out, seq, fe, cov, k),
                                exp.max_frames, exp.delta, k, cfg.initializer.ransac_seed))
    return jobs
