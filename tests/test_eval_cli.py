"""`momentba eval`: experiment-file errors, a 2-job run scored like `evaluate_run`, resume, missing
sequences, repeats, --workers 2 against --workers 1."""
import json
from pathlib import Path

import pytest

from momentba_plugin.cli import main
from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.io import load_sequence
from momentba_plugin.vo.evaluation import evaluate_run
from momentba_plugin.evaluation.experiment import load_experiment, plan_jobs
from momentba_plugin.evaluation.jobs import is_finished

SEQ = "synthetic:hospital:15:0"
EXPERIMENT = f"""
sequences: [{{path: "{SEQ}", name: tiny hospital}}]
frontends: [ncc]
covariances: [constant, anisotropic]
vo_config:
  frontend: {{num_features: 120}}
delta: 1
"""
SCORES = ("frames_total", "frames_tracked", "tracked_fraction", "t_rel", "r_rel", "ate", "pairs")


def _write(tmp_path, text, name="exp.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, key", [
    ("sequences: [{path: 'synthetic:room:5'}]\nfrontend: [ncc]\n", "'frontend'"),
    ("sequences: [{path: 'synthetic:room:5', nmae: x}]\n", "sequences[0].nmae"),
    ("sequences: [{path: 'synthetic:room:5'}]\ncovariances: [anisotropc]\n", "covariances"),
    ("sequences: [{path: 'synthetic:room:5'}]\ndelta: 0\n", "delta"),
    ("sequences: [{path: 'synthetic:room:5'}]\nvo_config: {tracking: {min_inlers: 3}}\n", "tracking.min_inlers"),
    ("frontends: [ncc]\n", "sequences"),
    ("sequences: [{path: 'synthetic:room:5'}]\nrotation_unit: [deg, rad]\n", "rotation_unit"),
    ("sequences: [{path: 'synthetic:room:5'}]\nrepeats: 0\n", "repeats"),
    ("sequences: [{path: 'synthetic:room:5'}]\nmin_tracked_fraction: 1.5\n", "min_tracked_fraction"),
    ("sequences: [{path: 'synthetic:room:5'}]\nreferences: [opencv, colmap]\n", "references"),
    ("sequences: [{path: 'synthetic:room:5'}]\ntables: [paper, figure]\n", "tables"),
    ("sequences: [{glob: '/data/*/Hard/P*'}]\n", "sequences[0].glob"),
    ("sequences: [{path: a, glob: '*'}]\n", "sequences[0]"),
    ("root: $MOMENTBA_SURELY_UNSET_VAR\nsequences: [a]\n", "MOMENTBA_SURELY_UNSET_VAR"),
])
def test_bad_experiment_names_file_and_key(tmp_path, text, key):
    path = _write(tmp_path, text, "bad_exp.yaml")
    with pytest.raises(ConfigError) as err:
        load_experiment(path)
    assert "bad_exp.yaml" in str(err.value) and key in str(err.value)


def test_bad_key_through_the_cli_exits_2(tmp_path, capsys):
    path = _write(tmp_path, "sequences: [{path: 'synthetic:room:5'}]\nmax_frame: 3\n", "bad_exp.yaml")
    rc = main(["eval", str(path), "--out", str(tmp_path / "o"), "--quiet", "--no-report"])
    err = capsys.readouterr().err
    assert rc == 2 and "bad_exp.yaml" in err and "max_frame" in err


def test_relative_paths_are_taken_from_the_experiment_folder(tmp_path):
    (tmp_path / "vo.yaml").write_text("frontend:\n  num_features: 77\n")
    sub = tmp_path / "configs"
    sub.mkdir()
    exp = load_experiment(_write(sub, "sequences: [{path: ../data/seq}]\nvo_config: ../vo.yaml\n"))
    assert exp.sequences[0].path == str((tmp_path / "data" / "seq").resolve())
    assert exp.vo_config.frontend.num_features == 77


def test_missing_sequence_is_listed_and_skipped(tmp_path, capsys, caplog):
    path = _write(tmp_path, f"sequences: [{{path: '{SEQ}'}}, {{path: nowhere, name: gone}}]\n"
                            "vo_config: {frontend: {num_features: 120}}\ncovariances: [constant]\nmax_frames: 8\n")
    assert main(["eval", str(path), "--out", str(tmp_path / "o"), "--quiet", "--no-report"]) == 0
    captured = capsys.readouterr()
    assert "'gone' not found at " + str(tmp_path / "nowhere") in caplog.text
    data = json.loads((tmp_path / "o" / "results.json").read_text())
    assert data["skipped_sequences"] == [{"name": "gone", "path": str(tmp_path / "nowhere")}]
    assert [r["sequence"] for r in data["rows"]] == [SEQ]
    assert "skipped: gone (" in captured.out and not (tmp_path / "o" / "gone").exists()


def test_only_missing_sequences_is_a_dataset_error_before_any_run(tmp_path, capsys):
    path = _write(tmp_path, "sequences: [{path: nowhere}, {path: nor_here}]\n")
    rc = main(["eval", str(path), "--out", str(tmp_path / "o"), "--quiet", "--no-report"])
    assert rc == 2 and "none of the 2 sequences exists" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    with pytest.raises(DatasetError):
        from momentba_plugin.evaluation.pipeline import run_experiment
        run_experiment(load_experiment(path), tmp_path / "o", quiet=True)


def test_malformed_sequence_is_a_dataset_error_before_any_run(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    path = _write(tmp_path, f"sequences: [{{path: '{SEQ}'}}, {{path: empty}}]\n")
    rc = main(["eval", str(path), "--out", str(tmp_path / "o"), "--quiet", "--no-report"])
    assert rc == 2 and "empty" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def two_jobs(tmp_path_factory):
    """One sequential 2-job run (ncc constant / anisotropic) shared by the tests below."""
    tmp = tmp_path_factory.mktemp("eval")
    path = _write(tmp, EXPERIMENT)
    out = tmp / "out"
    assert main(["eval", str(path), "--out", str(out), "--quiet", "--no-report"]) == 0
    return path, out


def test_two_jobs_results_equal_evaluate_run_on_the_run_folders(two_jobs, capsys):
    _, out = two_jobs
    data = json.loads((out / "results.json").read_text())
    rows = data["rows"]
    assert [(r["frontend"], r["covariance"]) for r in rows] == [("ncc", "constant"), ("ncc", "anisotropic")]
    seq = load_sequence(SEQ)
    for r in rows:
        run_dir = out / "tiny_hospital" / f"ncc_{r['covariance']}"
        assert r["run_dir"] == str(run_dir) and r["status"] == "finished" and r["valid"]
        assert (r["sequence"], r["sequence_name"], r["method"]) == (SEQ, "tiny hospital", f"ncc {r['covariance']}")
        run = json.loads((run_dir / "run.json").read_text())
        assert run["settings"]["config"]["frontend"]["covariance"] == r["covariance"]
        assert run["settings"]["config"]["frontend"]["num_features"] == 120
        reference = evaluate_run(seq, run_dir, delta=1)
        assert reference["r_rel"] is not None
        for key in SCORES:
            assert r[key] == pytest.approx(reference[key], rel=1e-12), key
    change = next(c for c in data["changes"] if c["statistic"] == "r_rel")
    assert change["change"] == pytest.approx((rows[1]["r_rel"] - rows[0]["r_rel"]) / rows[0]["r_rel"])
    md = (out / "results.md").read_text()
    assert "| Method | tiny hospital t_rel | tiny hospital r_rel | Avg t_rel | Avg r_rel |" in md
    assert "| ncc constant |" in md and "| ncc anisotropic |" in md
    for name in ("results.csv", "results.tex", "results_tables.tex"):
        assert (out / name).is_file(), name


def test_resume_skips_finished_runs_and_force_reruns(two_jobs, capsys):
    path, out = two_jobs
    run_json = out / "tiny_hospital" / "ncc_constant" / "run.json"
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/*/run.json")}
    assert main(["eval", str(path), "--out", str(out), "--quiet", "--no-report"]) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert all(r["reused"] for r in rows)
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/*/run.json")} == before
    # an unfinished run is run again; the finished one is kept
    data = json.loads(run_json.read_text())
    run_json.write_text(json.dumps({**data, "status": "interrupted"}))
    assert main(["eval", str(path), "--out", str(out), "--quiet", "--no-report"]) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [r["reused"] for r in rows] == [False, True]
    assert json.loads(run_json.read_text())["status"] == "finished"
    capsys.readouterr()


def test_changed_vo_settings_are_not_reused(two_jobs, tmp_path):
    path, out = two_jobs
    changed = _write(tmp_path, path.read_text().replace("num_features: 120", "num_features: 110"))
    assert all(is_finished(j) for j in plan_jobs(load_experiment(path), out))
    assert not any(is_finished(j) for j in plan_jobs(load_experiment(changed), out))


def test_two_workers_give_the_numbers_of_one(two_jobs, tmp_path):
    path, out = two_jobs
    assert main(["eval", str(path), "--out", str(tmp_path / "w2"), "--workers", "2", "--quiet", "--no-report"]) == 0
    one = json.loads((out / "results.json").read_text())["rows"]
    two = json.loads((tmp_path / "w2" / "results.json").read_text())["rows"]
    assert [(r["frontend"], r["covariance"]) for r in two] == [(r["frontend"], r["covariance"]) for r in one]
    for a, b in zip(one, two):
        for key in SCORES:
            assert b[key] == pytest.approx(a[key], rel=1e-9, abs=1e-12), key


def test_orb_runs_once_per_sequence(tmp_path):
    exp = load_experiment(_write(tmp_path, "sequences: [{path: 'synthetic:room:5'}]\nfrontends: [ncc, orb]\n"))
    jobs = plan_jobs(exp, tmp_path / "o")
    assert [(j.frontend, j.covariance) for j in jobs] == [("ncc", "constant"), ("ncc", "anisotropic"), ("orb", "octave")]
    assert [j.config.frontend.kind for j in jobs] == ["ncc", "ncc", "orb"]
    assert jobs[1].run_dir == str(tmp_path / "o" / "synthetic_room_5" / "ncc_anisotropic")


def test_shipped_experiments_load(shared_data):
    from pathlib import Path

    configs = Path(__file__).resolve().parents[1] / "eval" / "experiments"
    example = load_experiment(configs / "example.yaml")
    assert [s.path for s in example.sequences] == ["synthetic:hospital:60:0", "synthetic:room:60:0"]
    suite = load_experiment(configs / "synthetic_suite.yaml")
    assert len(suite.sequences) == 14 and tuple(suite.frontends) == ("ncc", "learned")
    clips = load_experiment(configs / "shared_clips.yaml")
    for spec, folder in zip(clips.sequences, ("kitti_odometry", "tartanair_hospital_P000", "euroc_V1_01_micro")):
        assert spec.path == str(shared_data(folder))


def test_repeats_plan_seeds_and_folders(tmp_path):
    exp = load_experiment(_write(tmp_path, "sequences: [{path: 'synthetic:room:5', name: R}]\nrepeats: 3\n"
                                           "frontends: [ncc, orb]\ncovariances: [anisotropic]\n"
                                           "references: [opencv]\nvo_config: {initializer: {ransac_seed: 7}}\n"))
    jobs = plan_jobs(exp, tmp_path / "o")
    assert [(j.method, j.repeat, j.seed, j.config.initializer.ransac_seed) for j in jobs] == [
        ("ncc anisotropic", 0, 7, 7), ("ncc anisotropic", 1, 8, 8), ("ncc anisotropic", 2, 9, 9),
        ("orb", 0, 7, 7), ("orb", 1, 8, 8), ("orb", 2, 9, 9), ("OpenCV two-view", 0, 7, 7)]
    assert [Path(j.run_dir).name for j in jobs[:3]] == ["ncc_anisotropic", "ncc_anisotropic_r1", "ncc_anisotropic_r2"]
    # only the seed differs between repeats
    a, b = jobs[0].config.to_dict(), jobs[1].config.to_dict()
    a["initializer"].pop("ransac_seed"), b["initializer"].pop("ransac_seed")
    assert a == b


def test_dry_run_prints_the_matrix_and_runs_nothing(tmp_path, capsys):
    path = _write(tmp_path, f"sequences: [{{path: '{SEQ}', name: S}}, {{path: absent, name: A}}]\nrepeats: 2\n")
    assert main(["eval", str(path), "--out", str(tmp_path / "o"), "--dry-run", "--quiet", "--no-report"]) == 0
    out = capsys.readouterr().out
    assert out.count("| S | ncc ") == 4 and out.count("| run |") == 4
    assert out.count("skip: sequence missing") == 4 and "8 jobs over 2 sequences (1 missing); 4 to run." in out
    assert not (tmp_path / "o").exists()


def test_repeats_are_run_scored_and_summarised(tmp_path):
    path = _write(tmp_path, EXPERIMENT.replace("covariances: [constant, anisotropic]", "covariances: [anisotropic]")
                  + "repeats: 2\n")
    out = tmp_path / "o"
    assert main(["eval", str(path), "--out", str(out), "--quiet", "--no-report"]) == 0
    data = json.loads((out / "results.json").read_text())
    assert [(r["repeat"], r["seed"]) for r in data["rows"]] == [(0, 0), (1, 1)]
    for r in data["rows"]:
        run = json.loads((Path(r["run_dir"]) / "run.json").read_text())
        assert run["settings"]["config"]["initializer"]["ransac_seed"] == r["seed"] == run["settings"]["seed"]
    (cell,) = data["cells"]
    values = [r["r_rel"] for r in data["rows"]]
    assert cell["runs"] == 2 and cell["mean"]["r_rel"] == pytest.approx(sum(values) / 2)
    assert cell["std"]["r_rel"] == pytest.approx(abs(values[0] - values[1]) / 2 ** 0.5)


def test_report_gets_the_long_form_rows_and_the_markdown_tables(two_jobs, monkeypatch, capsys):
    import momentba_plugin.evaluation.report as report

    path, out = two_jobs
    seen = {}

    def fake_write_report(out_dir, rows, tables):
        seen.update(out_dir=out_dir, rows=rows, tables=tables)
        return out_dir / "report.html"

    monkeypatch.setattr(report, "write_report", fake_write_report)
    assert main(["eval", str(path), "--out", str(out), "--quiet"]) == 0
    assert seen["out_dir"] == out and f"report: {out / 'report.html'}" in capsys.readouterr().out
    keys = {"run_dir", "sequence", "sequence_name", "method", "frontend", "covariance", "repeat", "t_rel", "r_rel",
            "frames_tracked", "frames_total"}
    assert len(seen["rows"]) == 2 and all(keys <= set(r) for r in seen["rows"])
    assert all((Path(r["run_dir"]) / "trajectory.txt").is_file() for r in seen["rows"])
    assert list(seen["tables"]) == ["RPE per sequence (paper layout)", "Frames tracked", "anisotropic vs constant"]
    assert seen["tables"]["Frames tracked"].startswith("| Method | tiny hospital |")


def test_sigterm_ends_the_experiment_after_the_current_run(tmp_path):
    """SIGTERM stops the running job after its current frame (as `momentba run`) and starts no
    further job; the tables are written from the rows so far and the exit status is 130."""
    import signal
    import subprocess
    import sys

    from conftest import interrupt_when_written

    path = _write(tmp_path, EXPERIMENT.replace('"synthetic:hospital:15:0"', '"synthetic:hospital:200:0"'))
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "momentba_plugin.cli", "eval", str(path), "--out", str(out),
                             "--quiet", "--no-report"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    traj = out / "tiny_hospital" / "ncc_constant" / "trajectory.txt"
    assert interrupt_when_written(proc, traj, 3, lambda: proc.send_signal(signal.SIGTERM), timeout_s=300) == 130
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [(r["method"], r["status"], r["valid"]) for r in rows] == [("ncc constant", "interrupted", False)]
    assert not (out / "tiny_hospital" / "ncc_anisotropic").exists()
    assert "run interrupted" in (out / "results.md").read_text()


def test_ray_backend_without_ray_names_the_extra(tmp_path, monkeypatch, capsys):
    import sys

    from momentba_plugin.evaluation.backends import run_jobs

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    jobs = plan_jobs(load_experiment(_write(tmp_path, f"sequences: ['{SEQ}']\n")), tmp_path / "o")
    with pytest.raises(ConfigError, match=r"momentba\[distributed\]"):
        run_jobs(jobs, backend="ray")
    assert main(["eval", str(tmp_path / "exp.yaml"), "--out", str(tmp_path / "o"), "--repeats", "0"]) == 2
    assert "--repeats" in capsys.readouterr().err
