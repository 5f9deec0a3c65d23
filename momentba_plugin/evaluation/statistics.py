"""Statistics over an experiment's runs: which runs count, the mean ± std of each table cell over
repeats, the averages over sequences, and the anisotropic-vs-constant change with a paired
bootstrap confidence interval.

Lost / partial run policy (`run_exclusion`): a run counts ("valid") only when it finished, was
scored (ground truth for at least delta + 2 tracked frames) and tracked at least
`min_tracked_fraction` of its frames (default 0.9). RPE over the tracked part of a run that lost
most of the sequence is not comparable with a full run, so:

- a cell whose runs are all valid is *complete*: mean ± std (ddof 1) over its repeats, ranked;
- a cell with an invalid run is *incomplete*: shown marked (†) with the mean over its valid runs
  (over its scored runs when none is valid), never ranked, and footnoted with each invalid run's
  reason;
- Avg is the mean over the sequences where *every* method's cell is complete (so every method is
  averaged over the same sequences); the sequences left out are footnoted.

Units: t_rel m/frame (ground-truth units), r_rel deg/frame as `evaluate_run` gives them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATISTICS = ("t_rel", "r_rel")


def run_exclusion(row: dict, min_tracked_fraction: float) -> str:
    """'' when the run counts, else why not (status, not scored, too few frames tracked)."""
    if row["status"] != "finished":
        return f"run {row['status']}"
    if row["r_rel"] is None or row["t_rel"] is None:
        return f"lost (tracked {row['frames_tracked']}/{row['frames_total']} frames, too few scored)"
    if row["tracked_fraction"] < min_tracked_fraction:
        return (f"partial: tracked {row['frames_tracked']}/{row['frames_total']} frames "
                f"({100 * row['tracked_fraction']:.0f} % < {100 * min_tracked_fraction:.0f} %)")
    return ""


def annotate(rows, min_tracked_fraction: float) -> list:
    """The rows with `excluded` (the reason, '' when valid) and `valid` added (new dicts)."""
    out = []
    for r in rows:
        reason = run_exclusion(r, min_tracked_fraction)
        out.append({**r, "excluded": reason, "valid": not reason})
    return out


@dataclass
class Cell:
    """The runs of one method on one sequence (its repeats)."""

    runs: list
    mean: dict = field(default_factory=dict)   # statistic -> mean over the counted runs (None: none)
    std: dict = field(default_factory=dict)    # statistic -> std (ddof 1) over them (None: < 2 runs)

    @property
    def complete(self) -> bool:
        return bool(self.runs) and all(r["valid"] for r in self.runs)

    @property
    def valid_runs(self) -> int:
        return sum(r["valid"] for r in self.runs)

    @property
    def frames_tracked(self) -> float:
        return float(np.mean([r["frames_tracked"] for r in self.runs]))

    @property
    def frames_total(self) -> int:
        return max(r["frames_total"] for r in self.runs)


def make_cell(runs) -> Cell:
    """Mean ± std over the valid runs, or over the scored runs when none is valid."""
    counted = [r for r in runs if r["valid"]] or [r for r in runs if r["r_rel"] is not None]
    cell = Cell(list(runs))
    for s in STATISTICS:
        values = np.array([r[s] for r in counted], float)
        cell.mean[s] = float(values.mean()) if len(values) else None
        cell.std[s] = float(values.std(ddof=1)) if len(values) > 1 else None
    return cell


@dataclass
class Summary:
    """Cells of (method, sequence name), in the rows' order, and the averages over common sequences."""

    methods: list
    sequences: list
    cells: dict
    common: list            # sequences where every method's cell is complete
    average: dict           # method -> {statistic: mean over `common` of the cell means} (None: no common)


def summarize(rows) -> Summary:
    """Cells and averages of annotated rows (`annotate`)."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    sequences = list(dict.fromkeys(r["sequence_name"] for r in rows))
    grouped: dict = {}
    for r in rows:
        grouped.setdefault((r["method"], r["sequence_name"]), []).append(r)
    cells = {key: make_cell(runs) for key, runs in grouped.items()}
    common = [s for s in sequences if all((m, s) in cells and cells[m, s].complete for m in methods)]
    average = {m: {s: float(np.mean([cells[m, q].mean[s] for q in common])) if common else None
                   for s in STATISTICS} for m in methods}
    return Summary(methods, sequences, cells, common, average)


def bootstrap_change(pairs: dict, *, n_boot: int = 10000, level: float = 0.95, seed: int = 0) -> dict:
    """Mean relative change and its percentile bootstrap interval, paired over sequences x repeats.

    pairs: {sequence: [(baseline, treatment), ...]} (one pair per repeat, same seed on both sides).
    Per pair d = (treatment - baseline) / baseline; per sequence the mean of its d; overall the mean
    over sequences of those. The interval resamples in two stages as the data were drawn: sequences
    with replacement, then each drawn sequence's repeats with replacement.
    Returns {change, low, high, sequences, pairs, per_sequence: {seq: {change, low, high, pairs}}},
    the per-sequence intervals resampling that sequence's repeats."""
    rng = np.random.default_rng(seed)
    alpha = (1.0 - level) / 2.0
    d = {s: np.array([(t - b) / b for b, t in p], float) for s, p in pairs.items() if p}
    names = list(d)
    if not names:
        return {"change": None, "low": None, "high": None, "sequences": 0, "pairs": 0, "per_sequence": {}}

    def interval(values):
        return float(np.quantile(values, alpha)), float(np.quantile(values, 1.0 - alpha))

    per_sequence = {}
    for s in names:
        boot = d[s][rng.integers(len(d[s]), size=(n_boot, len(d[s])))].mean(axis=1)
        low, high = interval(boot)
        per_sequence[s] = {"change": float(d[s].mean()), "low": low, "high": high, "pairs": len(d[s])}
    means = _two_stage_means({s: d[s][:, None] for s in names}, n_boot, rng)[..., 0]
    low, high = interval(means.mean(axis=1))
    return {"change": float(np.mean([per_sequence[s]["change"] for s in names])), "low": low, "high": high,
            "sequences": len(names), "pairs": int(sum(len(v) for v in d.values())), "per_sequence": per_sequence}


def bootstrap_ratio_of_means(pairs: dict, *, n_boot: int = 10000, level: float = 0.95, seed: int = 0) -> dict:
    """Relative change of the mean, mean(treatment) / mean(baseline) - 1, and its percentile
    bootstrap interval, resampled in two stages as `bootstrap_change` does (groups, then their
    pairs); each group weighs equally (the means are means of group means). Unlike the mean of
    per-pair changes it is not dominated by pairs with a small baseline.
    pairs: {group: [(baseline, treatment), ...]}. Returns {change, low, high, baseline, treatment,
    sequences, pairs} (baseline / treatment: the two means)."""
    rng = np.random.default_rng(seed)
    alpha = (1.0 - level) / 2.0
    columns = {s: np.array(p, float).reshape(-1, 2) for s, p in pairs.items() if p}
    if not columns:
        return {"change": None, "low": None, "high": None, "baseline": None, "treatment": None,
                "sequences": 0, "pairs": 0}
    b, t = np.mean([c.mean(axis=0) for c in columns.values()], axis=0)
    means = _two_stage_means(columns, n_boot, rng).mean(axis=1)  # (n_boot, 2)
    ratio = means[:, 1] / means[:, 0] - 1.0
    return {"change": float(t / b - 1.0), "low": float(np.quantile(ratio, alpha)),
            "high": float(np.quantile(ratio, 1.0 - alpha)), "baseline": float(b), "treatment": float(t),
            "sequences": len(columns), "pairs": int(sum(len(c) for c in columns.values()))}


def _two_stage_means(columns: dict, n_boot: int, rng) -> np.ndarray:
    """(n_boot, groups, m): per bootstrap draw, `len(columns)` groups drawn with replacement, and for
    each drawn group the column means of its rows (n_g, m) resampled with replacement."""
    names = list(columns)
    drawn = rng.integers(len(names), size=(n_boot, len(names)))
    m = next(iter(columns.values())).shape[1]
    means = np.empty(drawn.shape + (m,))
    for j, s in enumerate(names):
        slots = drawn == j
        k, n = int(slots.sum()), len(columns[s])
        means[slots] = columns[s][rng.integers(n, size=(k, n))].mean(axis=1)
    return means


def covariance_changes(rows, baseline: str = "constant", treatment: str = "anisotropic", **bootstrap) -> list:
    """Per front-end with both modes and per statistic: `bootstrap_change` of treatment vs baseline
    over the (sequence, repeat) pairs where both runs are valid (annotated rows):
    [{frontend, statistic, baseline, treatment, excluded_pairs, **bootstrap_change}]."""
    by = {(r["frontend"], r["covariance"], r["sequence_name"], r["repeat"]): r for r in rows}
    out = []
    for fe in dict.fromkeys(r["frontend"] for r in rows):
        keys = [(s, k) for (f, c, s, k) in by if f == fe and c == baseline and (fe, treatment, s, k) in by]
        if not keys:
            continue
        for stat in STATISTICS:
            pairs, excluded = {}, 0
            for s, k in keys:
                b, t = by[fe, baseline, s, k], by[fe, treatment, s, k]
                if b["valid"] and t["valid"] and b[stat] > 0:
                    pairs.setdefault(s, []).append((b[stat], t[stat]))
                else:
                    excluded += 1
            out.append({"frontend": fe, "statistic": stat, "baseline": baseline, "treatment": treatment,
                        "excluded_pairs": excluded, **bootstrap_change(pairs, **bootstrap)})
    return out
