"""The experiment's tables in the paper's layouts, as Markdown and LaTeX (booktabs), and the long-form
CSV (one row per run, every statistic).

- ``paper``: rows = methods, columns = each sequence's t_rel and r_rel, then Avg (see
  `statistics` for what Avg averages); best bold, second underlined (lower is better; complete cells
  only); incomplete cells marked †, footnoted.
- ``tracked``: the same rows and sequences, frames tracked (mean over repeats) / frames, and the
  valid runs of each cell.
- ``ablation``: one table per statistic, rows = methods (the covariance mode alone when one
  front-end), columns = sequences, then Avg (the paper's KITTI ablation).
- ``change``: the anisotropic-vs-constant change per front-end and sequence, with its paired
  bootstrap interval (`statistics.covariance_changes`).

Units: t_rel m/frame; r_rel deg/frame or, with ``rotation_unit="rad"``, rad/frame.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field

from momentba_plugin.evaluation.statistics import STATISTICS, Summary

#: the long-form CSV's columns (t_rel m/frame, r_rel deg/frame, ate m, whatever the table unit)
CSV_COLUMNS = ("sequence_name", "sequence", "method", "frontend", "covariance", "repeat", "seed", "status",
               "valid", "excluded", "reused", "frames_total", "frames_tracked", "tracked_fraction", "t_rel",
               "r_rel", "ate", "pairs", "delta", "fps", "run_dir")
UNIT_FACTOR = {"deg": 1.0, "rad": math.pi / 180.0}
#: LaTeX column heads of the statistics
TEX_SYMBOL = {"t_rel": r"$t_\mathrm{rel}$", "r_rel": r"$r_\mathrm{rel}$"}


@dataclass
class Num:
    """A table number: mean (± std), printed with `decimals`; style '' / 'best' / 'second';
    `dagger` marks an incomplete cell (printed in parentheses)."""

    mean: float | None
    std: float | None = None
    decimals: int = 4
    style: str = ""
    dagger: bool = False


@dataclass
class Percent:
    """A relative change (fraction) with its interval, printed in %."""

    change: float | None
    low: float | None = None
    high: float | None = None


@dataclass
class Table:
    title: str
    columns: list                 # column labels after the first ("Method")
    rows: list                    # [label, cell, cell, ...]; a cell is a str, Num or Percent
    groups: list = field(default_factory=list)   # [(label, span)] over `columns`; [] for none
    notes: list = field(default_factory=list)
    first: str = "Method"


def decimals_for(values) -> int:
    """Decimals that give the smallest non-zero |value| three significant digits (2 to 6)."""
    finite = [abs(v) for v in values if v is not None and math.isfinite(v) and v != 0]
    if not finite:
        return 4
    return int(min(6, max(2, 2 - math.floor(math.log10(min(finite))))))


def std_text(std: float, decimals: int) -> str:
    """`std` with the column's decimals, or with as many more (up to 8) as its first significant digit
    needs (a spread that rounds to 0.0000 says nothing)."""
    if std > 0 and math.isfinite(std):
        decimals = max(decimals, min(8, -math.floor(math.log10(std))))
    return f"{std:.{decimals}f}"


def _rank(nums) -> None:
    """Style the lowest complete mean 'best' and the next distinct one 'second' (ties share)."""
    values = sorted({round(n.mean, n.decimals) for n in nums if not n.dagger and n.mean is not None})
    for n in nums:
        if n.dagger or n.mean is None:
            continue
        v = round(n.mean, n.decimals)
        n.style = "best" if v == values[0] else ("second" if len(values) > 1 and v == values[1] else "")


def _column(summary: Summary, seq: str, stat: str, factor: float) -> list:
    out = []
    for m in summary.methods:
        cell = summary.cells.get((m, seq))
        if cell is None:
            out.append(Num(None))
            continue
        mean, std = cell.mean[stat], cell.std[stat]
        out.append(Num(None if mean is None else mean * factor, None if std is None else std * factor,
                       dagger=not cell.complete))
    return out


def _average_column(summary: Summary, stat: str, factor: float) -> list:
    return [Num(None if summary.average[m][stat] is None else summary.average[m][stat] * factor)
            for m in summary.methods]


def _finish(columns) -> None:
    """Decimals per column, then ranks."""
    for col in columns:
        d = decimals_for([n.mean for n in col])
        for n in col:
            n.decimals = d
        _rank(col)


def _unit_note(stats, unit: str, delta: int, repeats: int) -> str:
    names = {"t_rel": "t_rel in m/frame", "r_rel": f"r_rel in {unit}/frame"}
    spread = (f"mean ± std over {repeats} repeats (RANSAC seeds), references once (deterministic)"
              if repeats > 1 else "one run per cell")
    return (f"{', '.join(names[s] for s in stats)} (RPE, delta {delta}, Sim(3)-aligned); {spread}; "
            f"best bold, second underlined.")


def _policy_notes(summary: Summary, min_tracked_fraction: float, missing) -> list:
    notes = []
    if summary.common and len(summary.common) < len(summary.sequences):
        left = [s for s in summary.sequences if s not in summary.common]
        notes.append(f"Avg over the {len(summary.common)} sequences that every method tracked completely; "
                     f"left out: {', '.join(left)}.")
    elif not summary.common:
        notes.append("Avg: no sequence was tracked completely by every method.")
    incomplete = [(key, cell) for key, cell in summary.cells.items() if not cell.complete]
    if incomplete:
        notes.append(f"† incomplete cell, not ranked: a run counts when it finished and tracked ≥ "
                     f"{100 * min_tracked_fraction:.0f} % of the frames; the value shown is over the valid runs "
                     f"(over the scored runs when none is valid).")
    for (m, s), cell in incomplete:
        why = "; ".join(f"repeat {r['repeat']}: {r['excluded']}" for r in cell.runs if r["excluded"])
        notes.append(f"† {s}, {m}: {cell.valid_runs} of {len(cell.runs)} runs valid ({why}).")
    if missing:
        notes.append("Not found under the dataset root, skipped: " + ", ".join(f"{s.name} ({s.path})" for s in missing) + ".")
    return notes


def paper_table(summary: Summary, *, unit="deg", delta=1, repeats=1, min_tracked_fraction=0.9, missing=()) -> Table:
    """Methods x (sequence: t_rel, r_rel) + Avg."""
    factor = {"t_rel": 1.0, "r_rel": UNIT_FACTOR[unit]}
    columns = []
    for seq in summary.sequences:
        columns += [_column(summary, seq, s, factor[s]) for s in STATISTICS]
    columns += [_average_column(summary, s, factor[s]) for s in STATISTICS]
    _finish(columns)
    groups = [(seq, 2) for seq in summary.sequences] + [("Avg", 2)]
    rows = [[m] + [col[i] for col in columns] for i, m in enumerate(summary.methods)]
    notes = [_unit_note(STATISTICS, unit, delta, repeats)] + _policy_notes(summary, min_tracked_fraction, missing)
    return Table("RPE per sequence (paper layout)", list(STATISTICS) * (len(groups)), rows, groups, notes)


def tracked_table(summary: Summary) -> Table:
    """Methods x sequences: frames tracked (mean over repeats) / frames, and valid runs."""
    rows = []
    for m in summary.methods:
        row = [m]
        for seq in summary.sequences:
            cell = summary.cells.get((m, seq))
            if cell is None:
                row.append("–")
                continue
            mark = "" if cell.complete else " †"
            row.append(f"{cell.frames_tracked:.0f}/{cell.frames_total} ({cell.valid_runs}/{len(cell.runs)} runs){mark}")
        rows.append(row)
    return Table("Frames tracked", list(summary.sequences), rows,
                 notes=["Frames tracked (mean over repeats) / frames of the sequence (valid runs / runs); † as in the RPE table."])


def ablation_tables(summary: Summary, frontends: dict, *, unit="deg", delta=1, repeats=1,
                    min_tracked_fraction=0.9, missing=()) -> list:
    """One table per statistic: methods x sequences + Avg; rows named by covariance mode alone when
    every method has one front-end (`frontends`: method -> front-end)."""
    single = len(set(frontends.values())) == 1
    label = {m: m.split(" ", 1)[1] if single and " " in m else m for m in summary.methods}
    tables = []
    for stat in STATISTICS:
        factor = 1.0 if stat == "t_rel" else UNIT_FACTOR[unit]
        columns = [_column(summary, seq, stat, factor) for seq in summary.sequences]
        columns.append(_average_column(summary, stat, factor))
        _finish(columns)
        rows = [[label[m]] + [col[i] for col in columns] for i, m in enumerate(summary.methods)]
        title = f"Ablation: {stat}" + (f" ({next(iter(frontends.values()))} front-end)" if single else "")
        notes = [_unit_note([stat], unit, delta, repeats)] + _policy_notes(summary, min_tracked_fraction, missing)
        tables.append(Table(title, list(summary.sequences) + ["Avg"], rows, notes=notes,
                            first="Covariance" if single else "Method"))
    return tables


def change_table(changes: list, sequences: list, *, level: float = 0.95) -> Table:
    """Per front-end and statistic: the relative change treatment vs baseline per sequence and over
    all sequences, each with its bootstrap interval."""
    rows = []
    for c in changes:
        per = c["per_sequence"]
        rows.append([f"{c['frontend']} {c['statistic']}"]
                    + [Percent(per[s]["change"], per[s]["low"], per[s]["high"]) if s in per else "–" for s in sequences]
                    + [Percent(c["change"], c["low"], c["high"])])
    first = changes[0] if changes else {"treatment": "anisotropic", "baseline": "constant"}
    notes = [f"Relative change ({first['treatment']} − {first['baseline']}) / {first['baseline']} per "
             f"(sequence, repeat) pair with the same seed, averaged; [{100 * level:.0f} % paired bootstrap "
             f"interval]: per sequence over its repeats, 'all' over sequences then repeats (10000 "
             f"resamples, seed 0). Pairs with an invalid run are left out"
             + (": " + ", ".join(f"{c['frontend']} {c['statistic']} {c['excluded_pairs']}"
                                 for c in changes if c["excluded_pairs"]) if any(c["excluded_pairs"] for c in changes)
                else " (none here)") + "."]
    return Table(f"{first['treatment']} vs {first['baseline']}", list(sequences) + ["all"], rows,
                 notes=notes, first="Front-end, statistic")


# --- Markdown ---------------------------------------------------------------------------------------

def _md_cell(cell) -> str:
    if isinstance(cell, str):
        return cell
    if isinstance(cell, Percent):
        if cell.change is None:
            return "–"
        return f"{100 * cell.change:+.1f} % [{100 * cell.low:+.1f}, {100 * cell.high:+.1f}]"
    if cell.mean is None:
        return "lost †" if cell.dagger else "–"
    text = f"{cell.mean:.{cell.decimals}f}" + (f" ± {std_text(cell.std, cell.decimals)}" if cell.std is not None else "")
    if cell.dagger:
        return f"({text}) †"
    return {"best": f"**{text}**", "second": f"<u>{text}</u>"}.get(cell.style, text)


def to_markdown(table: Table) -> str:
    if table.groups:
        labels, i = [], 0
        for name, span in table.groups:
            labels += [f"{name} {c}" for c in table.columns[i:i + span]]
            i += span
    else:
        labels = table.columns
    lines = [f"| {table.first} | " + " | ".join(labels) + " |", "| --- |" + " ---: |" * len(labels)]
    lines += ["| " + " | ".join([str(r[0])] + [_md_cell(c) for c in r[1:]]) + " |" for r in table.rows]
    return "\n".join(lines + [""] + table.notes)


# --- LaTeX (booktabs) -------------------------------------------------------------------------------

_TEX_ESCAPE = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
               "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
               "±": r"$\pm$", "†": r"$^\dagger$", "–": "--", "−": "$-$", "≥": r"$\geq$", "×": r"$\times$"}


def tex_escape(text: str) -> str:
    """`text` safe in LaTeX text mode (specials escaped, ± † – − ≥ × as math)."""
    return "".join(_TEX_ESCAPE.get(ch, ch) for ch in str(text))


def _tex_num(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}" if x >= 0 else f"$-${-x:.{decimals}f}"


def _tex_cell(cell) -> str:
    if isinstance(cell, str):
        return tex_escape(cell)
    if isinstance(cell, Percent):
        if cell.change is None:
            return "--"
        return (f"${100 * cell.change:+.1f}$\\,\\% "
                f"{{\\scriptsize [${100 * cell.low:+.1f}$, ${100 * cell.high:+.1f}$]}}")
    if cell.mean is None:
        return r"lost$^\dagger$" if cell.dagger else "--"
    text = _tex_num(cell.mean, cell.decimals)
    if cell.std is not None:
        text += rf"{{\scriptsize\,$\pm$\,{std_text(cell.std, cell.decimals)}}}"
    if cell.dagger:
        return f"({text})$^\\dagger$"
    return {"best": rf"\textbf{{{text}}}", "second": rf"\underline{{{text}}}"}.get(cell.style, text)


def to_latex(table: Table, label: str) -> str:
    """A `table` float with a booktabs tabular (needs \\usepackage{booktabs})."""
    n = len(table.columns)
    head = []
    if table.groups:
        i, parts, rules = 2, [""], []
        for name, span in table.groups:
            parts.append(rf"\multicolumn{{{span}}}{{c}}{{{tex_escape(name)}}}")
            rules.append(rf"\cmidrule(lr){{{i}-{i + span - 1}}}")
            i += span
        head += [" & ".join(parts) + r" \\", " ".join(rules)]
    subs = [TEX_SYMBOL.get(c, tex_escape(c)) for c in table.columns]
    head.append(" & ".join([tex_escape(table.first)] + subs) + r" \\")
    body = [" & ".join([tex_escape(r[0])] + [_tex_cell(c) for c in r[1:]]) + r" \\" for r in table.rows]
    notes = [tex_escape(note) for note in table.notes]
    return "\n".join([r"\begin{table}[t]", r"\centering", r"\small",
                      rf"\caption{{{tex_escape(table.title)}}}", rf"\label{{tab:{label}}}",
                      r"\begin{tabular}{l" + "r" * n + "}", r"\toprule", *head, r"\midrule", *body,
                      r"\bottomrule", r"\end{tabular}",
                      *([r"\par\smallskip\begin{minipage}{\linewidth}\footnotesize",
                         *(note + r"\par" for note in notes), r"\end{minipage}"] if notes else []),
                      r"\end{table}"])


def latex_document(tables_tex) -> str:
    """A stand-alone LaTeX document holding the given table floats (compiles with pdflatex)."""
    return "\n".join([r"\documentclass{article}", r"\usepackage[T1]{fontenc}", r"\usepackage{booktabs}",
                      r"\usepackage[landscape,margin=1cm]{geometry}", r"\begin{document}",
                      *(t + "\n" for t in tables_tex), r"\end{document}", ""])


# --- CSV --------------------------------------------------------------------------------------------

def to_csv(rows) -> str:
    """Long form: one line per run, the columns of CSV_COLUMNS (empty where a value is None)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: "" if r.get(k) is None else r.get(k) for k in CSV_COLUMNS})
    return buf.getvalue()
