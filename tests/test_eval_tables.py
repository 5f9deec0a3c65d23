"""evaluation.tables and results: the paper layout (best bold, second underlined, † cells, Avg over the
common sequences), the KITTI ablation layout, rad units, the long-form CSV, and LaTeX that compiles
with pdflatex (parsed for structure where pdflatex is absent)."""
import csv
import io
import math
import re
import shutil
import subprocess

import pytest

from momentba_plugin.evaluation import tables as tb
from momentba_plugin.evaluation.experiment import experiment_from_dict
from momentba_plugin.evaluation.results import build_tables, write_results
from momentba_plugin.evaluation.statistics import annotate, summarize


def run(seq, fe, cov, repeat, r_rel, t_rel, tracked=10):
    method = fe if cov == "octave" else f"{fe} {cov}"
    return {"sequence": f"/data/{seq}", "sequence_name": seq, "method": method, "frontend": fe, "covariance": cov,
            "repeat": repeat, "seed": repeat, "status": "finished", "reused": False, "delta": 1, "r_rel": r_rel,
            "t_rel": t_rel, "ate": 0.1, "pairs": tracked - 2, "fps": 20.0, "frames_tracked": tracked,
            "frames_total": 10, "tracked_fraction": tracked / 10, "run_dir": f"/out/{seq}/{fe}_{cov}_{repeat}"}


#: S1, S2 complete; S3: anisotropic repeat 1 tracked 5/10 (partial)
ROWS = [run(s, "ncc", c, k, r, t, tracked)
        for s, base in (("S1", 1.0), ("S2", 2.0), ("S3", 4.0))
        for c, f in (("constant", 0.30), ("isotropic", 0.25), ("anisotropic", 0.20))
        for k, (r, t, tracked) in enumerate([(base * f, base * f / 10, 10),
                                              (base * f * 1.5, base * f / 5, 5 if (s, c) == ("S3", "anisotropic") else 10)])]


def _exp(**extra):
    return experiment_from_dict({"sequences": ["synthetic:room:5"], "repeats": 2, **extra})


def _paper_lines(rows=ROWS, **extra):
    _, _, tables, _ = build_tables(rows, _exp(**extra))
    return tb.to_markdown(tables[0]).splitlines()


def test_paper_layout_markdown():
    lines = _paper_lines()
    assert lines[0] == ("| Method | S1 t_rel | S1 r_rel | S2 t_rel | S2 r_rel | S3 t_rel | S3 r_rel | Avg t_rel | "
                        "Avg r_rel |")
    # S1 r_rel: constant 0.3/0.45 -> 0.375; isotropic 0.3125; anisotropic 0.25 (best), std |a-b|/sqrt 2;
    # three significant digits for the column's smallest value
    const, iso, aniso = lines[2].split(" | "), lines[3].split(" | "), lines[4].split(" | ")
    assert const[0] == "| ncc constant" and aniso[2] == f"**0.250 ± {0.1 / math.sqrt(2):.3f}**"
    assert iso[2] == f"<u>0.312 ± {0.125 / math.sqrt(2):.3f}</u>" and const[2].startswith("0.375 ± ")
    # S3 anisotropic: one valid run -> its value, marked, unranked; isotropic becomes best there
    assert aniso[6] == "(0.800) †" and iso[6].startswith("**1.250 ± ")
    # Avg over S1, S2 only: anisotropic r_rel = mean(0.25, 0.5), constant mean(0.375, 0.75)
    assert aniso[-1] == "**0.375** |" and lines[2].endswith("| 0.562 |")
    notes = "\n".join(lines)
    assert "Avg over the 2 sequences that every method tracked completely; left out: S3." in notes
    assert "† S3, ncc anisotropic: 1 of 2 runs valid (repeat 1: partial: tracked 5/10 frames (50 % < 90 %))" in notes
    assert "t_rel in m/frame, r_rel in deg/frame" in notes and "mean ± std over 2 repeats" in notes


def test_rotation_in_radians():
    deg, rad = _paper_lines(), _paper_lines(rotation_unit="rad")
    assert "r_rel in rad/frame" in "\n".join(rad)
    value = float(re.search(r"\*\*([0-9.]+) ±", rad[4].split(" | ")[2]).group(1))
    assert value == pytest.approx(0.25 * math.pi / 180, rel=1e-3)
    assert rad[4].split(" | ")[1] == deg[4].split(" | ")[1]  # t_rel unchanged


def test_ablation_layout():
    _, _, tables, _ = build_tables(ROWS, _exp(tables=["ablation"]))
    t_tab, r_tab = tables[0], tables[1]
    assert (t_tab.title, r_tab.title) == ("Ablation: t_rel (ncc front-end)", "Ablation: r_rel (ncc front-end)")
    lines = tb.to_markdown(r_tab).splitlines()
    assert lines[0] == "| Covariance | S1 | S2 | S3 | Avg |"
    assert [line.split(" | ")[0] for line in lines[2:5]] == ["| constant", "| isotropic", "| anisotropic"]
    assert "r_rel in deg/frame" in lines[6] and "t_rel" not in lines[6]
    assert [t.title for t in tables[2:]] == ["Frames tracked", "anisotropic vs constant"]


def test_tracked_and_change_tables():
    _, _, tables, changes = build_tables(ROWS, _exp())
    tracked = tb.to_markdown(tables[1]).splitlines()
    assert tracked[0] == "| Method | S1 | S2 | S3 |"
    assert tracked[4] == "| ncc anisotropic | 10/10 (2/2 runs) | 10/10 (2/2 runs) | 8/10 (1/2 runs) † |"
    change = tb.to_markdown(tables[2]).splitlines()
    # r_rel: every pair (constant, anisotropic) is -1/3 exactly
    assert change[3] == "| ncc r_rel | -33.3 % [-33.3, -33.3] | -33.3 % [-33.3, -33.3] | -33.3 % [-33.3, -33.3] | -33.3 % [-33.3, -33.3] |"
    assert "ncc r_rel 1" in change[-1]  # S3 repeat 1 left out of the pairs
    assert next(c for c in changes if c["statistic"] == "r_rel")["pairs"] == 5


def test_long_form_csv_has_one_line_per_run(tmp_path):
    rows, _ = write_results(ROWS, _exp(), tmp_path)
    read = list(csv.DictReader(io.StringIO((tmp_path / "results.csv").read_text())))
    assert tuple(read[0]) == tb.CSV_COLUMNS and len(read) == len(ROWS)
    for line, row in zip(read, ROWS):
        assert (line["sequence_name"], line["method"], int(line["repeat"])) == (row["sequence_name"], row["method"], row["repeat"])
        assert float(line["r_rel"]) == row["r_rel"] and float(line["t_rel"]) == row["t_rel"]
    partial = [line for line in read if line["valid"] == "False"]
    assert len(partial) == 1 and partial[0]["excluded"].startswith("partial: tracked 5/10")
    assert rows[0]["valid"] is True and "excluded" in rows[0]


def test_std_keeps_its_first_significant_digit():
    assert tb.std_text(0.00003, 4) == "0.00003" and tb.std_text(0.0123, 4) == "0.0123"
    assert tb.std_text(0.0, 4) == "0.0000" and tb.std_text(4e-12, 3) == "0.00000000"
    assert tb._md_cell(tb.Num(0.0421, 0.00003, 4)) == "0.0421 ± 0.00003"


def test_latex_escapes_and_math():
    assert tb.tex_escape("MH_01 & 5 % #x ±†") == r"MH\_01 \& 5 \% \#x $\pm$$^\dagger$"
    assert tb._tex_cell(tb.Num(-0.5, 0.1, 2, "best")) == r"\textbf{$-$0.50{\scriptsize\,$\pm$\,0.10}}"


def _check_latex_structure(text: str):
    for table in re.findall(r"\\begin\{tabular\}\{(l r*)\}(.*?)\\end\{tabular\}", text, re.S):
        spec, body = table
        columns = len(spec)
        assert body.index(r"\toprule") < body.index(r"\midrule") < body.index(r"\bottomrule")
        for line in body.split(r"\midrule")[1].split(r"\bottomrule")[0].strip().splitlines():
            assert line.endswith(r"\\") and line.count("&") == columns - 1 - line.count(r"\&"), line
    assert text.count("{") == text.count("}") + text.count(r"\}") - text.count(r"\{")


def test_latex_compiles(tmp_path):
    write_results(ROWS + [dict(r, sequence_name="MH_01 & co", method=r["method"] + " #2") for r in ROWS[:2]],
                  _exp(tables=["paper", "ablation"]), tmp_path)
    text = (tmp_path / "results.tex").read_text()
    assert text.count(r"\begin{table}") == 5 and r"\usepackage{booktabs}" in text
    _check_latex_structure(text)
    if shutil.which("pdflatex") is None:
        pytest.skip("pdflatex not installed: structure parsed only (apt-get install texlive-latex-recommended)")
    proc = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", "results.tex"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:]
    assert (tmp_path / "results.pdf").stat().st_size > 1000
    assert "Undefined control sequence" not in proc.stdout and "Missing $" not in proc.stdout


def test_summary_keeps_row_order():
    s = summarize(annotate(ROWS, 0.9))
    assert s.methods == ["ncc constant", "ncc isotropic", "ncc anisotropic"] and s.sequences == ["S1", "S2", "S3"]
