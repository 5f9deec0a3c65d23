"""`momentba run`'s accuracy summary and trajectory.png, and OUT/report.html: the Markdown converter,
a self-contained page from real runs, and the page in a real headless browser (Chromium)."""
import base64
import contextlib
import io
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from momentba_plugin.cli import main
from momentba_plugin.evaluation.report import markdown_to_html, write_report

SEQUENCE = "synthetic:room:14"
SMALL = "frontend:\n  kind: ncc\n  num_features: 120\ninitializer:\n  min_matches: 60\n"
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two `momentba run`s of a tiny synthetic sequence (ncc, anisotropic and constant): their folders,
    printed outputs and the report rows built from them."""
    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.evaluation import evaluate_run

    root = tmp_path_factory.mktemp("report")
    cfg = root / "small.yaml"
    cfg.write_text(SMALL)
    seq = load_sequence(SEQUENCE)
    rows, printed = [], {}
    for cov in ("anisotropic", "constant"):
        out = root / f"run_{cov}"
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main(["run", SEQUENCE, "--out", str(out), "--config", str(cfg), "--cov", cov]) == 0
        printed[cov] = buf.getvalue()
        r = evaluate_run(seq, out)
        rows.append({"run_dir": str(out), "sequence": SEQUENCE, "sequence_name": "room", "method": f"ncc {cov}",
                     "frontend": "ncc", "covariance": cov, "repeat": 0, "t_rel": r["t_rel"], "r_rel": r["r_rel"],
                     "frames_tracked": r["frames_tracked"], "frames_total": r["frames_total"]})
    return root, rows, printed


def test_run_prints_the_rpe_summary_evo_gives_and_draws_the_trajectory(runs):
    """The printed t_rel / r_rel are evo's RPE (delta 1 frame, Sim(3)-aligned) of trajectory.txt against
    the ground truth of the tracked frames; trajectory.png is drawn."""
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.core.trajectory import PosePath3D

    from momentba_plugin.io import load_sequence
    from momentba_plugin.vo.evaluation import load_run

    root, rows, printed = runs
    text = printed["anisotropic"]
    m = re.search(r"t_rel ([0-9.e+-]+) m/frame, r_rel ([0-9.e+-]+) deg/frame, ATE ([0-9.e+-]+) m; (\d+)/(\d+) frames", text)
    assert m, text
    _, T, idx = load_run(root / "run_anisotropic")
    gt = load_sequence(SEQUENCE).groundtruth[idx]
    ref, est = PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(T))
    est.align(ref, correct_scale=True)
    expected = []
    for relation in (evo_metrics.PoseRelation.translation_part, evo_metrics.PoseRelation.rotation_angle_deg):
        rpe = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        expected.append(rpe.get_statistic(evo_metrics.StatisticsType.mean))
    assert float(m.group(1)) == pytest.approx(expected[0], rel=1e-3)
    assert float(m.group(2)) == pytest.approx(expected[1], rel=1e-3)
    assert (int(m.group(4)), int(m.group(5))) == (len(idx), 14)
    png = cv2.imread(str(root / "run_anisotropic" / "trajectory.png"), cv2.IMREAD_GRAYSCALE)
    assert png is not None and png.std() > 10


def test_markdown_to_html_converts_pipe_tables_headings_and_marks():
    md = ("# Paper layout\n\nt_rel in m/frame, *r_rel* in deg/frame.\n\n"
          "| method | P000 t_rel | Avg |\n|:---|---:|:---:|\n"
          "| learned anisotropic | **0.012** | <u>0.020</u> |\n| ncc a\\|b <script>x</script> | 0.015 ± 0.002 | – |\n\n"
          "a | line that is no table")
    out = markdown_to_html(md)
    assert "<h3>Paper layout</h3>" in out and "<p>t_rel in m/frame, *r_rel* in deg/frame.</p>" in out
    assert out.count("<table>") == 1 and out.count("<tr>") == 3 and len(re.findall(r"<th[ >]", out)) == 3
    assert '<th style="text-align:left">method</th>' in out and '<td style="text-align:right"><strong>0.012</strong></td>' in out
    assert '<td style="text-align:center"><u>0.020</u></td>' in out
    assert "ncc a|b &lt;script&gt;x&lt;/script&gt;" in out and "<script>" not in out
    assert "<p>a | line that is no table</p>" in out


@pytest.fixture(scope="module")
def report(runs):
    root, rows, _ = runs
    tables = {"RPE (paper layout)": "| method | room t_rel | room r_rel |\n|---|---:|---:|\n"
                                    + "\n".join(f"| {r['method']} | {r['t_rel']:.4g} | {r['r_rel']:.4g} |" for r in rows),
              "notes": "Runs of a tiny synthetic sequence."}
    return write_report(root / "eval", rows, tables), rows


def test_report_is_self_contained_with_tables_figures_and_covariance_statistics(report):
    path, rows = report
    page = path.read_text()
    assert path.name == "report.html"
    sources = re.findall(r'<img src="([^"]+)"', page)
    assert len(sources) == 4  # trajectories, r_rel per frame, covstats histograms, calibration (ncc)
    for src in sources:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert not re.search(r'(src|href)="(?!data:)', page)  # nothing outside the file
    assert page.count("<table>") == 3  # the RPE table, the runs of 'room', the covariance statistics
    assert all(r["method"] in page for r in rows)
    assert "1.6–3.6" in page and "n/a" in page and "ncc tracker" in page


def _browser():
    for name in BROWSERS:
        exe = shutil.which(name)
        if exe:
            return exe
    pytest.skip("no Chromium found (tried " + ", ".join(BROWSERS) + "): `make browser` installs Debian's chromium")


def _headless(exe, *args, timeout=120):
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--virtual-time-budget=5000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def test_report_in_a_headless_browser(report, tmp_path):
    """Chromium loads the page: its DOM has the tables, every image decoded (the page marks each with
    its natural size), and a screenshot is not blank."""
    exe = _browser()
    path, _ = report
    url = path.resolve().as_uri()
    dom = _headless(exe, "--dump-dom", url)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert dom.stdout.count("<table>") == 3
    sizes = re.findall(r'<img [^>]*data-size="(\d+)x(\d+)"', dom.stdout)
    assert len(sizes) == 4 and all(int(w) > 200 and int(h) > 200 for w, h in sizes)
    shot = tmp_path / "report.png"
    res = _headless(exe, f"--screenshot={shot}", "--window-size=1280,2400", url)
    assert res.returncode == 0 and shot.exists(), res.stderr[-2000:]
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2400, 1280)
    assert img.std() > 20 and (img.min(axis=2) < 200).mean() > 0.02  # text, tables and figures, not a blank page


def test_report_names_what_it_cannot_draw(tmp_path):
    """A run folder without run.json and a sequence that does not load are reported on the page."""
    rows = [{"run_dir": str(tmp_path / "never_ran"), "sequence": str(tmp_path / "no_such_sequence"),
             "sequence_name": "gone", "method": "ncc constant", "frontend": "ncc", "covariance": "constant",
             "repeat": 0, "t_rel": None, "r_rel": None, "frames_tracked": 0, "frames_total": 0}]
    page = write_report(tmp_path / "out", rows, {"t": "| a |\n|---|\n| 1 |"}, covariance_statistics=False).read_text()
    notes = re.findall(r'<p class="note">([^<]*)</p>', page)
    assert len(notes) == 2 and "no run.json" in notes[0] and "cannot load" in notes[1]
    assert "<img" not in page and page.count("<table>") == 2
