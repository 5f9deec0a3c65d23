"""`OUT/report.html`: one self-contained page (no external file, style or script: tables as HTML,
figures inlined as base64 PNG) with the experiment's tables, per sequence the trajectory comparison
and r_rel per frame of its runs, and the covariance statistics per feature type on the experiment's
labelled synthetic sequences (with the calibration figure, error vs predicted sigma).

    write_report(out_dir, rows, tables) -> out_dir / "report.html"

``rows``: one dict per run with at least ``run_dir`` (folder with trajectory.txt and run.json),
``sequence`` (path or ``synthetic:...`` spec for `io.load_sequence`), ``sequence_name``, ``method``,
``frontend``, ``covariance``, ``repeat``, ``t_rel``, ``r_rel``, ``frames_tracked``, ``frames_total``.
``tables``: title -> Markdown text (pipe tables; ``**bold**``, ``<u>underlined</u>`` and ``<br>``
kept, headings and paragraphs converted; see `markdown_to_html`). The PNGs are also written to
out_dir/figures/. A part that cannot be drawn (a sequence that does not load, a run without poses)
is reported on the page and in the log, not left out silently.
"""
from __future__ import annotations

import base64
import html
import logging
import re
from pathlib import Path

log = logging.getLogger(__name__)

#: how many labelled synthetic sequences (the first ones) and frame pairs of each the covariance statistics use
#: (about 2000 valid tracks per front-end on three scenes: a few seconds)
COVSTATS_SEQUENCES = 3
COVSTATS_PAIRS = 1

STYLE = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0 1.6em; font-size: 0.85em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.55em; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
figure { display: inline-block; margin: 0.5em 1em 1em 0; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #ddd; } figcaption { font-size: 0.8em; color: #555; }
.note { color: #a33; }
"""
#: marks each image with its decoded size (data-size="W x H"; "0x0" when it did not decode) once the
#: page has loaded: what the headless-browser test reads
SIZE_SCRIPT = ("window.addEventListener('load', function () { document.querySelectorAll('img').forEach("
               "function (i) { i.setAttribute('data-size', i.naturalWidth + 'x' + i.naturalHeight); }); });")


# --- Markdown -------------------------------------------------------------------------------------
_KEPT_TAGS = re.compile(r"&lt;(/?u|br\s*/?)&gt;")


def inline_html(text: str) -> str:
    """Markdown inline text -> HTML: escaped, then ``**x**`` -> <strong>, `` `x` `` -> <code>, and the
    tags <u>, </u>, <br> kept (tables mark the second best <u>underlined</u>)."""
    out = html.escape(text.strip(), quote=False)
    out = _KEPT_TAGS.sub(lambda m: f"<{m.group(1)}>", out)
    out = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", out)
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", out)


def _cells(line: str) -> list[str]:
    """Cells of a pipe-table row (outer pipes optional, ``\\|`` is a literal bar)."""
    body = line.strip()
    body = body[1:] if body.startswith("|") else body
    body = body[:-1] if body.endswith("|") and not body.endswith("\\|") else body
    return [c.replace("\\|", "|") for c in re.split(r"(?<!\\)\|", body)]


_SEPARATOR = re.compile(r"^\s*:?-{1,}:?\s*$")


def _table_html(lines: list[str]) -> str:
    rows = [_cells(l) for l in lines]
    if len(rows) < 2 or not all(_SEPARATOR.match(c) for c in rows[1]):
        return "".join(f"<p>{inline_html(l)}</p>" for l in lines)  # not a table: a header needs a separator
    align = ["center" if c.strip().startswith(":") and c.strip().endswith(":") else
             "right" if c.strip().endswith(":") else "left" if c.strip().startswith(":") else "" for c in rows[1]]

    def row(cells, tag):
        tds = []
        for k, c in enumerate(cells):
            style = f' style="text-align:{align[k]}"' if k < len(align) and align[k] else ""
            tds.append(f"<{tag}{style}>{inline_html(c)}</{tag}>")
        return "<tr>" + "".join(tds) + "</tr>"

    head = row(rows[0], "th")
    body = "".join(row(r, "td") for r in rows[2:])
    return f"<table><thead>{head}</thead><tbody>{body}</tbody></table>"


def markdown_to_html(text: str) -> str:
    """The Markdown a table writer produces -> HTML: pipe tables (a header row, a ``---`` separator
    row with optional ``:`` alignment, body rows), ``#`` headings, paragraphs (blank-line separated)."""
    out, para, table = [], [], []

    def flush():
        if table:
            out.append(_table_html(table))
            table.clear()
        if para:
            out.append("<p>" + " ".join(inline_html(p) for p in para) + "</p>")
            para.clear()

    for line in text.splitlines():
        s = line.strip()
        if s.startswith("|"):
            if para:
                flush()
            table.append(s)
            continue
        flush()
        heading = re.match(r"^(#{1,6})\s+(.*)$", s)
        if heading:
            level = min(len(heading.group(1)) + 2, 6)  # the page's own h1/h2 stay above
            out.append(f"<h{level}>{inline_html(heading.group(2))}</h{level}>")
        elif s:
            para.append(s)
    flush()
    return "\n".join(out)


# --- page parts -----------------------------------------------------------------------------------
def figure_html(path: Path, caption: str) -> str:
    """<figure> with the PNG at `path` inlined as base64."""
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    cap = html.escape(caption)
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{cap}">'
            f"<figcaption>{cap}</figcaption></figure>")


def _note(text: str) -> str:
    log.warning("report: %s", text)
    return f'<p class="note">{html.escape(text)}</p>'


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).strip("_") or "sequence"


def _label(row: dict) -> str:
    return str(row.get("method") or f"{row.get('frontend')} {row.get('covariance')}")


def _fmt(value, digits=4) -> str:
    return "–" if value is None else f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def _runs_table(rows: list[dict]) -> str:
    head = "| method | repeat | t_rel (m/frame) | r_rel (deg/frame) | frames tracked |\n|---|---|---|---|---|\n"
    body = "\n".join(f"| {_label(r)} | {r.get('repeat', 0)} | {_fmt(r.get('t_rel'))} | {_fmt(r.get('r_rel'))} | "
                     f"{r.get('frames_tracked')}/{r.get('frames_total')} |" for r in rows)
    return markdown_to_html(head + body)


def _sequence_section(name: str, rows: list[dict], figures: Path) -> list[str]:
    """Runs table, trajectory comparison and r_rel per frame of one sequence (first repeat of each method)."""
    from momentba_plugin.errors import MomentBAError
    from momentba_plugin.evaluation.figures import r_rel_figure, trajectory_figure
    from momentba_plugin.io import load_sequence

    parts = [f"<h3>{html.escape(name)}</h3>", _runs_table(rows)]
    first = {}
    for r in sorted(rows, key=lambda r: r.get("repeat", 0)):
        first.setdefault(_label(r), r)
    runs = []
    for label, r in first.items():
        if (Path(r["run_dir"]) / "run.json").exists():
            runs.append((label, r["run_dir"]))
        else:
            parts.append(_note(f"{name}, {label}: no run.json in {r['run_dir']}; not drawn"))
    try:
        sequence = load_sequence(rows[0]["sequence"])
    except MomentBAError as exc:
        return parts + [_note(f"{name}: cannot load {rows[0]['sequence']}: {exc}")]
    if not sequence.groundtruth_valid.any():
        return parts + [_note(f"{name}: the sequence has no ground truth; no trajectory figure")]
    if not runs:
        return parts
    slug = _slug(name)
    try:
        parts.append(figure_html(trajectory_figure(sequence, runs, figures / f"trajectory_{slug}.png"),
                                 f"{name}: ground truth and the first repeat of each method, Sim(3)-aligned, top view"))
        parts.append(figure_html(r_rel_figure(sequence, runs, figures / f"r_rel_{slug}.png"),
                                 f"{name}: r_rel per frame (RPE delta 1, Sim(3)-aligned)"))
    except MomentBAError as exc:
        parts.append(_note(f"{name}: figures failed: {exc}"))
    return parts


def _labelled_synthetic(rows: list[dict]) -> list[str]:
    """The distinct sequence specs among rows that are synthetic scenes (they carry texture labels), at
    most COVSTATS_SEQUENCES of them."""
    from momentba_plugin.errors import MomentBAError
    from momentba_plugin.io import load_sequence

    specs = []
    for r in rows:
        spec = str(r["sequence"])
        if spec in specs:
            continue
        if spec.startswith("synthetic:") or (Path(spec) / "labels").is_dir():
            specs.append(spec)
    labelled = []
    for spec in specs[:COVSTATS_SEQUENCES]:
        try:
            seq = load_sequence(spec)
        except MomentBAError as exc:
            log.warning("report: covariance statistics leave out %s: %s", spec, exc)
            continue
        if len(seq) >= 2 and seq[0].labels is not None:
            labelled.append(spec)
    return labelled


def covariance_section(specs: list[str], frontends: list[str], figures: Path) -> list[str]:
    """Covariance statistics per feature type (`feature_statistics`) of each front-end on the labelled
    synthetic sequences `specs`, their histograms and the calibration figure (error vs predicted sigma:
    the tracker's moments and the covariances as the BA weighs them)."""
    from momentba_plugin.errors import MomentBAError
    from momentba_plugin.evaluation.feature_statistics import feature_statistics
    from momentba_plugin.evaluation.figures import plot_calibration, plot_feature_histograms

    parts = ["<h2>Covariance statistics per feature type</h2>"]
    if not specs:
        return parts + ["<p>No labelled synthetic sequence in this experiment (they carry the texture labels).</p>"]
    for kind in frontends:
        try:
            r = feature_statistics(specs, frontend=kind, pairs=COVSTATS_PAIRS)
        except MomentBAError as exc:
            parts.append(_note(f"covariance statistics, {kind}: {exc}"))
            continue
        s, st = r["samples"], r["settings"]
        parts.append(f"<h3>{kind} tracker</h3>")
        parts.append(f"<p>The VO's {kind} tracker and settings (tau {st['tau']:.4g}, sigma_w {st['sigma_w']:g} px, "
                     f"{st['num_features']} features), the first {COVSTATS_PAIRS} frame pair(s) of "
                     f"{html.escape(', '.join(r['sequences']))}: {len(s)} valid tracks, {r['mixed']} on mixed-class "
                     "patches left out. Paper: only the range of the anisotropy medians (1.6–3.6) is known here; "
                     "n/a = not known.</p>")
        parts.append(markdown_to_html(r["markdown"]))
        parts.append(figure_html(plot_feature_histograms(s, figures / f"covstats_{kind}.png", f"{kind} tracker"),
                                 f"{kind}: covariance statistics per feature type"))
        series = [(f"{kind} moments", s.sigma, s.error)]
        if st["calibration"] is not None:
            series.append((f"{kind} as the BA weighs them", s.sigma_ba, s.error))
        parts.append(figure_html(plot_calibration(series, figures / f"calibration_{kind}.png",
                                                  f"{kind}: error vs predicted σ (truth: depth + poses)"),
                                 f"{kind}: binned predicted σ against the RMS error of those matches; y = x is calibrated"))
    return parts


def write_report(out_dir: Path, rows: list[dict], tables: dict[str, str], *, covariance_statistics: bool = True,
                 title: str = "MomentBA evaluation") -> Path:
    """Write out_dir/report.html (see the module docstring); returns its path."""
    out = Path(out_dir)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    parts = [f"<h1>{html.escape(title)}</h1>", "<h2>Tables</h2>"]
    for name, text in tables.items():
        parts += [f"<h3>{html.escape(name)}</h3>", markdown_to_html(text)]
    parts.append("<h2>Sequences</h2>")
    by_sequence: dict[str, list[dict]] = {}
    for r in rows:
        by_sequence.setdefault(str(r.get("sequence_name") or r["sequence"]), []).append(r)
    for name, seq_rows in by_sequence.items():
        parts += _sequence_section(name, seq_rows, figures)
    if covariance_statistics:
        kinds = [k for k in ("learned", "ncc") if any(r.get("frontend") == k for r in rows)] or ["learned"]
        parts += covariance_section(_labelled_synthetic(rows), kinds, figures)
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>\n"
            + "\n".join(parts) + f"\n<script>{SIZE_SCRIPT}</script>\n</body></html>\n")
    path = out / "report.html"
    path.write_text(page, encoding="utf-8")
    return path
