"""The files an experiment's rows become, in OUT:

- ``results.csv``: long form, one line per run (`tables.CSV_COLUMNS`);
- ``results.md``: the tables as Markdown, each under a heading;
- ``results_tables.tex``: the tables as LaTeX floats (booktabs) to ``\\input`` in a paper;
  ``results.tex``: the same in a stand-alone document (``pdflatex results.tex``);
- ``results.json``: the experiment's settings, the rows, the cells (mean, std, valid runs), the
  averages, the anisotropic-vs-constant changes and the skipped sequences.
"""
from __future__ import annotations

import json
from pathlib import Path

from momentba_plugin.evaluation import tables as tb
from momentba_plugin.evaluation.experiment import Experiment
from momentba_plugin.evaluation.statistics import annotate, covariance_changes, summarize


def build_tables(rows, exp: Experiment) -> tuple:
    """(annotated rows, [Table], changes) of raw rows and their experiment."""
    rows = annotate(rows, exp.min_tracked_fraction)
    summary = summarize(rows)
    common = dict(unit=exp.rotation_unit, delta=exp.delta, repeats=exp.repeats,
                  min_tracked_fraction=exp.min_tracked_fraction, missing=exp.missing)
    out = []
    if "paper" in exp.tables:
        out.append(tb.paper_table(summary, **common))
    if "ablation" in exp.tables:
        frontends = {r["method"]: r["frontend"] for r in rows}
        out += tb.ablation_tables(summary, frontends, **common)
    out.append(tb.tracked_table(summary))
    changes = covariance_changes(rows)
    if changes:
        out.append(tb.change_table(changes, summary.sequences))
    return rows, summary, out, changes


def markdown_document(tables: dict) -> str:
    """{title: Markdown table} as one Markdown text, each table under a '##' heading."""
    return "\n\n".join(f"## {title}\n\n{text}" for title, text in tables.items())


def _cells_json(summary) -> list:
    return [{"method": m, "sequence_name": s, "runs": len(c.runs), "valid_runs": c.valid_runs,
             "complete": c.complete, "mean": c.mean, "std": c.std, "frames_tracked": c.frames_tracked,
             "frames_total": c.frames_total} for (m, s), c in summary.cells.items()]


def write_results(rows, exp: Experiment, out) -> tuple:
    """Write the files of the module docstring; returns (annotated rows, {title: Markdown table})."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows, summary, tables, changes = build_tables(rows, exp)
    markdown = {t.title: tb.to_markdown(t) for t in tables}
    (out / "results.md").write_text(markdown_document(markdown) + "\n")
    floats = [tb.to_latex(t, f"momentba-{i}") for i, t in enumerate(tables)]
    (out / "results_tables.tex").write_text("\n\n".join(floats) + "\n")
    (out / "results.tex").write_text(tb.latex_document(floats))
    (out / "results.csv").write_text(tb.to_csv(rows))
    settings = {"experiment": exp.source, "root": exp.root, "repeats": exp.repeats, "delta": exp.delta,
                "min_tracked_fraction": exp.min_tracked_fraction, "rotation_unit": exp.rotation_unit,
                "units": {"t_rel": "m/frame", "r_rel": "deg/frame", "ate": "m"}}
    (out / "results.json").write_text(json.dumps(
        {**settings, "skipped_sequences": [{"name": s.name, "path": s.path} for s in exp.missing],
         "rows": rows, "cells": _cells_json(summary), "common_sequences": summary.common,
         "averages": summary.average, "changes": changes}, indent=1, default=float))
    return rows, markdown
