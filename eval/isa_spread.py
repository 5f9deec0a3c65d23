"""Cross-instruction-set spread of the VO experiments: the same `momentba eval` experiment run under
several floating-point settings (this CPU's own paths, the SSE-only settings of `make test-isa`, the
pure-torch covariance), compared run by run.

    python eval/isa_spread.py --run default=eval_out/shared_clips \\
                              --run sse=eval_out/isa/sse/shared_clips --run torch=eval_out/isa/torch/shared_clips \\
                              [--out eval_out/isa/shared_clips_spread.md]

Each --run is NAME=DIR, DIR a `momentba eval` output folder (its results.csv and run folders); the
first is the reference. The settings themselves are environment variables of the runs, e.g.

    ONEDNN_MAX_CPU_ISA=SSE41 ATEN_CPU_CAPABILITY=default MKL_ENABLE_INSTRUCTIONS=SSE4_2 \\
    MOMENTBA_FASTPATH_ISA=sse2 momentba eval eval/experiments/shared_clips.yaml --out DIR --repeats 1

Runs are matched on (sequence, method, repeat). Per run the table gives frames tracked and r_rel
(deg/frame) under each setting, the largest relative change of r_rel against the reference, and
the largest camera-position difference (in the estimate's own units, metres up to the monocular
scale) between the reference's trajectory and each other's at the same timestamps, without any
alignment: the runs start from the same initialisation, so identical arithmetic gives 0. The
summary gives per sequence the largest |relative change| over its runs, beside the reference's
run-to-run spread (std / mean of r_rel over the counted repeats of a cell, where the reference
has repeats; runs that tracked too little of the sequence are not counted),
so the two sources of variation can be compared.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from momentba_plugin.errors import MomentBAError
from momentba_plugin.io.trajectory import read_trajectory

Key = tuple  # (sequence name, method, repeat)


def parse_run(text: str) -> tuple:
    """'NAME=DIR' -> (NAME, Path(DIR)); a MomentBAError naming the argument when malformed."""
    name, sep, folder = text.partition("=")
    if not sep or not name or not folder:
        raise MomentBAError(f"--run {text!r}: expected NAME=DIR (e.g. sse=eval_out/isa/sse/shared_clips)")
    path = Path(folder)
    if not (path / "results.csv").is_file():
        raise MomentBAError(f"--run {text!r}: {path / 'results.csv'} does not exist (not a `momentba eval` output folder)")
    return name, path


def read_runs(folder: Path) -> dict:
    """The rows of FOLDER/results.csv keyed by (sequence, method, repeat), each with 'trajectory':
    the path of its run's trajectory.txt inside FOLDER (results.csv names run folders relative to
    where the experiment ran, so only their last two parts are used)."""
    runs = {}
    with open(folder / "results.csv", newline="") as f:
        for row in csv.DictReader(f):
            run_dir = Path(row["run_dir"])
            row["trajectory"] = folder / run_dir.parent.name / run_dir.name / "trajectory.txt"
            runs[(row["sequence_name"], row["method"], int(row["repeat"]))] = row
    return runs


def _number(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def _positions(path: Path):
    """(timestamps, camera positions of T_wc) of a trajectory file; None when it is missing or has
    no pose (a run that never initialised writes only the header)."""
    if not path.is_file() or not any(line.strip() and not line.startswith("#") for line in path.open()):
        return None
    t, T = read_trajectory(path)
    return np.round(t, 6), T[:, :3, 3]


def position_difference(reference: Path, other: Path) -> float:
    """Largest |p_ref - p_other| (estimate units) over the timestamps both trajectories have; 0 when
    neither has a pose, nan when only one has or they share no timestamp."""
    a, b = _positions(reference), _positions(other)
    if a is None and b is None:
        return 0.0
    if a is None or b is None:
        return math.nan
    common, ia, ib = np.intersect1d(a[0], b[0], return_indices=True)
    if len(common) == 0:
        return math.nan
    return float(np.max(np.linalg.norm(a[1][ia] - b[1][ib], axis=1)))


def compare(settings: list) -> list:
    """Per run of the reference (settings[0]) that every setting has: a dict with the key, tracked
    and r_rel per setting, the largest relative r_rel change and position difference."""
    (ref_name, ref_runs), others = settings[0], settings[1:]
    rows = []
    for key, ref in sorted(ref_runs.items()):
        if not all(key in runs for _, runs in others):
            continue
        r_ref = _number(ref["r_rel"])
        row = {"key": key, "tracked": {ref_name: ref["frames_tracked"]}, "r_rel": {ref_name: r_ref},
               "relative_change": 0.0, "position_difference": 0.0}
        for name, runs in others:
            other = runs[key]
            r = _number(other["r_rel"])
            row["tracked"][name] = other["frames_tracked"]
            row["r_rel"][name] = r
            change = abs(r - r_ref) / r_ref if r_ref else math.nan
            row["relative_change"] = max(row["relative_change"], change, key=_nan_largest)
            row["position_difference"] = max(row["position_difference"],
                                             position_difference(ref["trajectory"], other["trajectory"]),
                                             key=_nan_largest)
        rows.append(row)
    return rows


def _nan_largest(x: float) -> float:
    return math.inf if math.isnan(x) else x


def seed_spread(ref_runs: dict) -> dict:
    """Per sequence: the largest std / mean of r_rel over a cell's counted repeats (runs that
    `momentba eval` marks valid: tracked enough of the sequence; None without two of them)."""
    cells = defaultdict(list)
    for (sequence, method, _), row in ref_runs.items():
        r = _number(row["r_rel"])
        if row.get("valid") == "True" and not math.isnan(r):
            cells[(sequence, method)].append(r)
    spread = {}
    for (sequence, _), values in cells.items():
        if len(values) >= 2:
            spread[sequence] = max(spread.get(sequence) or 0.0, float(np.std(values, ddof=1) / np.mean(values)))
        else:
            spread.setdefault(sequence, None)
    return spread


def _fmt(x, spec: str) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def markdown(settings: list, rows: list) -> str:
    names = [name for name, _ in settings]
    head = (["sequence", "method", "repeat", "tracked (" + " / ".join(names) + ")"]
            + [f"r_rel {n}" for n in names] + ["largest relative change", "largest position difference"])
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + " |"]
    for row in rows:
        sequence, method, repeat = row["key"]
        cells = [sequence, method, str(repeat), " / ".join(row["tracked"][n] for n in names)]
        cells += [_fmt(row["r_rel"][n], ".6f") for n in names]
        cells += [_fmt(row["relative_change"], ".1e"), _fmt(row["position_difference"], ".1e")]
        lines.append("| " + " | ".join(cells) + " |")
    per_sequence = defaultdict(float)
    for row in rows:
        per_sequence[row["key"][0]] = max(per_sequence[row["key"][0]], row["relative_change"], key=_nan_largest)
    spread = seed_spread(settings[0][1])
    lines += ["", "| sequence | runs | largest relative change across settings | run-to-run spread (reference, std/mean) |",
              "| --- | ---: | ---: | ---: |"]
    for sequence, change in per_sequence.items():
        n = sum(1 for row in rows if row["key"][0] == sequence)
        lines.append(f"| {sequence} | {n} | {_fmt(change, '.1e')} | {_fmt(spread.get(sequence), '.1e')} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, metavar="NAME=DIR",
                        help="a setting's `momentba eval` output folder; the first is the reference")
    parser.add_argument("--out", help="also write the tables to this Markdown file")
    args = parser.parse_args(argv)
    try:
        parsed = [parse_run(text) for text in args.run]
    except MomentBAError as exc:
        parser.error(str(exc))
    if len(parsed) < 2:
        parser.error("--run: give at least two settings (the first is the reference)")
    settings = [(name, read_runs(folder)) for name, folder in parsed]
    rows = compare(settings)
    if not rows:
        parser.error("the folders share no (sequence, method, repeat) run")
    text = markdown(settings, rows)
    print(text, end="")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
