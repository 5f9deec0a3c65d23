"""`momentba eval`: experiment-file errors, a 2-job run scored like `evaluate_run`, resume, and
--workers 2 against --workers 1."""
import json

import pytest

from momentba_plugin.cli import main
from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.io import load_sequence
from momentba_plugin.vo.evaluation import evaluate_run
from momentba_plugin.vo.experiment import load_experiment, markdown_table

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
])
def test_bad_experiment_names_file_and_key(tmp_path, text, key):
    path = _write(tmp_path, text, "bad_exp.yaml")
    with pytest.raises(ConfigError) as err:
        load_experiment(path)
    assert "bad_exp.yaml" in str(err.value) and key in str(err.value)


def test_bad_key_through_the_cli_exits_2(tmp_path, capsys):
    path = _write(tmp_path, "sequences: [{path: 'synthetic:room:5'}]\nmax_frame: 3\n", "bad_exp.yaml")
    rc = main(["eval", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "bad_exp.yaml" in err and "max_frame" in err


def test_relative_paths_are_taken_from_the_experiment_folder(tmp_path):
    (tmp_path / "vo.yaml").write_text("frontend:\n  num_features: 77\n")
    sub = tmp_path / "configs"
    sub.mkdir()
    exp = load_experiment(_write(sub, "sequences: [{path: ../data/seq}]\nvo_config: ../vo.yaml\n"))
    assert exp.sequences[0].path == str((tmp_path / "data" / "seq").resolve())
    assert exp.vo_config.frontend.num_features == 77


def test_missing_sequence_is_a_dataset_error_before_any_run(tmp_path, capsys):
    path = _write(tmp_path, f"sequences: [{{path: '{SEQ}'}}, {{path: nowhere}}]\n")
    rc = main(["eval", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 2 and "error" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    with pytest.raises(DatasetError):
        from momentba_plugin.vo.experiment import run_experiment
        run_experiment(load_experiment(path), tmp_path / "o", quiet=True)


@pytest.fixture(scope="module")
def two_jobs(tmp_path_factory):
    """One sequential 2-job run (ncc constant / anisotropic) shared by the tests below."""
    tmp = tmp_path_factory.mktemp("eval")
    path = _write(tmp, EXPERIMENT)
    out = tmp / "out"
    assert main(["eval", str(path), "--out", str(out), "--quiet"]) == 0
    return path, out


def test_two_jobs_results_equal_evaluate_run_on_the_run_folders(two_jobs, capsys):
    _, out = two_jobs
    data = json.loads((out / "results.json").read_text())
    rows = data["rows"]
    assert [(r["frontend"], r["covariance"]) for r in rows] == [("ncc", "constant"), ("ncc", "anisotropic")]
    seq = load_sequence(SEQ)
    for r in rows:
        run_dir = out / "tiny_hospital" / f"ncc_{r['covariance']}"
        assert r["run_dir"] == str(run_dir) and r["status"] == "finished"
        run = json.loads((run_dir / "run.json").read_text())
        assert run["settings"]["config"]["frontend"]["covariance"] == r["covariance"]
        assert run["settings"]["config"]["frontend"]["num_features"] == 120
        reference = evaluate_run(seq, run_dir, delta=1)
        assert reference["r_rel"] is not None
        for key in SCORES:
            assert r[key] == pytest.approx(reference[key], rel=1e-12), key
    (change,) = data["anisotropic_vs_constant"]
    assert change["change"] == pytest.approx((rows[1]["r_rel"] - rows[0]["r_rel"]) / rows[0]["r_rel"])
    md = (out / "results.md").read_text()
    assert "| tiny hospital |" in md and "ncc constant" in md and "ncc anisotropic" in md
    assert f"{rows[0]['r_rel']:.4f} / {rows[0]['t_rel']:.5f}" in md


def test_resume_skips_finished_runs_and_force_reruns(two_jobs, capsys):
    path, out = two_jobs
    run_json = out / "tiny_hospital" / "ncc_constant" / "run.json"
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/*/run.json")}
    assert main(["eval", str(path), "--out", str(out), "--quiet"]) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert all(r["reused"] for r in rows)
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/*/run.json")} == before
    # an unfinished run is run again; the finished one is kept
    data = json.loads(run_json.read_text())
    run_json.write_text(json.dumps({**data, "status": "interrupted"}))
    assert main(["eval", str(path), "--out", str(out), "--quiet"]) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [r["reused"] for r in rows] == [False, True]
    assert json.loads(run_json.read_text())["status"] == "finished"
    capsys.readouterr()


def test_changed_vo_settings_are_not_reused(two_jobs, tmp_path):
    path, out = two_jobs
    changed = _write(tmp_path, path.read_text().replace("num_features: 120", "num_features: 110"))
    from momentba_plugin.vo.experiment import is_finished, plan_jobs

    assert all(is_finished(j) for j in plan_jobs(load_experiment(path), out))
    assert not any(is_finished(j) for j in plan_jobs(load_experiment(changed), out))


def test_two_workers_give_the_numbers_of_one(two_jobs, tmp_path):
    path, out = two_jobs
    assert main(["eval", str(path), "--out", str(tmp_path / "w2"), "--workers", "2", "--quiet"]) == 0
    one = json.loads((out / "results.json").read_text())["rows"]
    two = json.loads((tmp_path / "w2" / "results.json").read_text())["rows"]
    assert [(r["frontend"], r["covariance"]) for r in two] == [(r["frontend"], r["covariance"]) for r in one]
    for a, b in zip(one, two):
        for key in SCORES:
            assert b[key] == pytest.approx(a[key], rel=1e-9, abs=1e-12), key


def test_table_layout_and_missing_scores():
    rows = [{"sequence": "A", "frontend": "ncc", "covariance": "constant", "frames_tracked": 10,
             "frames_total": 12, "r_rel": 0.2, "t_rel": 0.01, "delta": 1},
            {"sequence": "A", "frontend": "ncc", "covariance": "anisotropic", "frames_tracked": 12,
             "frames_total": 12, "r_rel": 0.15, "t_rel": 0.008, "delta": 1},
            {"sequence": "B", "frontend": "ncc", "covariance": "constant", "frames_tracked": 0,
             "frames_total": 9, "r_rel": None, "t_rel": None, "delta": 1}]
    lines = markdown_table(rows).splitlines()
    assert lines[0] == "| sequence | ncc constant | ncc anisotropic |"
    assert lines[2] == "| A | 0.2000 / 0.01000 (10/12) | 0.1500 / 0.00800 (12/12) |"
    assert lines[3] == "| B | – / – (0/9) | – |"
    assert lines[-1] == "r_rel anisotropic vs constant: A ncc -25.0 %"


def test_suite_means_compare_modes_on_common_sequences():
    from momentba_plugin.vo.experiment import suite_means

    def row(seq, cov, r_rel, t_rel=0.01, tracked=10):
        return {"sequence": seq, "frontend": "ncc", "covariance": cov, "frames_tracked": tracked,
                "frames_total": 10, "r_rel": r_rel, "t_rel": t_rel, "delta": 1}

    rows = [row("A", "constant", 0.2), row("A", "anisotropic", 0.1, 0.02),
            row("B", "constant", 0.4), row("B", "anisotropic", 0.2, 0.04, 8),
            row("C", "constant", 1.0), row("C", "anisotropic", None, None, 0)]  # C: not scored by every mode
    means = {m["covariance"]: m for m in suite_means(rows)}
    assert means["constant"]["sequences"] == 2 and means["constant"]["r_rel"] == pytest.approx(0.3)
    assert means["anisotropic"]["r_rel"] == pytest.approx(0.15)
    assert means["anisotropic"]["t_rel"] == pytest.approx(0.03)
    assert (means["anisotropic"]["frames_tracked"], means["anisotropic"]["frames_total"]) == (18, 20)
    assert means["anisotropic vs constant"]["r_rel"] == pytest.approx(-0.5)
    assert "| ncc | anisotropic vs constant | 2 | -50.0 % | | |" in markdown_table(rows).splitlines()
    assert suite_means(rows[:2]) == []  # one sequence: no means


def test_orb_runs_once_per_sequence(tmp_path):
    from momentba_plugin.vo.experiment import plan_jobs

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
