"""The dataset presets (eval/experiments/euroc.yaml, tartanair_hard.yaml, kitti.yaml, kitti_ablation.yaml)
against dataset-shaped folders built here: the root from its environment variable or --root, the
job matrix of --dry-run, missing sequences listed and skipped, and every planned folder loadable by
the project's loaders (so the preset's paths are the layouts the loaders read)."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from momentba_plugin.cli import main
from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.evaluation.experiment import load_experiment, plan_jobs
from momentba_plugin.io import load_sequence

PRESETS = Path(__file__).resolve().parents[1] / "eval" / "experiments"
FRAMES = 3
POSE_ROWS = "\n".join(f"0 0 {0.1 * k} 0 0 0 1" for k in range(FRAMES))  # tx ty tz qx qy qz qw


def _png(path: Path, w=64, h=48):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 255, (h, w), dtype=np.uint8))


def make_euroc(root: Path, name: str):
    cam = root / name / "mav0" / "cam0"
    stamps = [1403636579763555584 + 50_000_000 * k for k in range(FRAMES)]
    for s in stamps:
        _png(cam / "data" / f"{s}.png")
    (cam / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(f"{s},{s}.png\n" for s in stamps))
    (cam / "sensor.yaml").write_text(
        "intrinsics: [40.0, 40.0, 32.0, 24.0]\nresolution: [64, 48]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n"
        "T_BS:\n  rows: 4\n  cols: 4\n  data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n")
    gt = root / name / "mav0" / "state_groundtruth_estimate0"
    gt.mkdir(parents=True)
    (gt / "data.csv").write_text("#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z\n"
                                 + "".join(f"{s},{0.1 * k},0,0,1,0,0,0\n" for k, s in enumerate(stamps)))


def make_tartanair(root: Path, env: str, traj: str):
    folder = root / env / "Hard" / traj
    for k in range(FRAMES):
        _png(folder / "image_left" / f"{k:06d}_left.png", 640, 480)
    (folder / "pose_left.txt").write_text(POSE_ROWS + "\n")


def make_kitti(root: Path, seq: str):
    folder = root / "sequences" / seq
    for k in range(FRAMES):
        _png(folder / "image_0" / f"{k:06d}.png")
    (folder / "calib.txt").write_text("P0: 40 0 32 0 0 40 24 0 0 0 1 0\n")
    (root / "poses").mkdir(exist_ok=True)
    (root / "poses" / f"{seq}.txt").write_text(
        "\n".join(f"1 0 0 0 0 1 0 0 0 0 1 {0.5 * k}" for k in range(FRAMES)) + "\n")


def _loads_everything_planned(exp, out):
    jobs = plan_jobs(exp, out, exp.present)
    for path in dict.fromkeys(j.sequence.path for j in jobs):
        seq = load_sequence(path)
        assert len(seq) == FRAMES and seq.groundtruth is not None and seq.groundtruth_valid.all(), path
    return jobs


def test_euroc_preset_from_the_environment_variable(tmp_path, monkeypatch, capsys):
    for name in ("MH_01_easy", "V1_02_medium", "V2_03_difficult"):
        make_euroc(tmp_path, name)
    monkeypatch.setenv("EUROC_ROOT", str(tmp_path))
    exp = load_experiment(PRESETS / "euroc.yaml")
    assert [s.name for s in exp.sequences] == ["MH01", "MH02", "MH03", "MH04", "MH05", "V101", "V102", "V103",
                                               "V201", "V202", "V203"]
    assert [s.name for s in exp.present] == ["MH01", "V102", "V203"]
    jobs = _loads_everything_planned(exp, tmp_path / "out")
    # learned, ncc x (constant, anisotropic) + orb, 3 repeats each; the reference once
    assert len(jobs) == 3 * (5 * 3 + 1)
    assert main(["eval", str(PRESETS / "euroc.yaml"), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.count("skip: sequence missing") == 8 * 16 and out.count("| run |") == 3 * 16
    assert f"missing: MH02 ({tmp_path / 'MH_02_easy'})" in out


def test_unset_variable_names_it_and_root_overrides(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("KITTI_ROOT", raising=False)
    with pytest.raises(ConfigError) as err:
        load_experiment(PRESETS / "kitti.yaml")
    assert "kitti.yaml" in str(err.value) and "KITTI_ROOT" in str(err.value) and "--root" in str(err.value)
    rc = main(["eval", str(PRESETS / "kitti.yaml"), "--out", str(tmp_path / "o"), "--dry-run"])
    assert rc == 2 and "KITTI_ROOT" in capsys.readouterr().err
    # --root wins over the variable
    make_kitti(tmp_path / "mine", "05")
    monkeypatch.setenv("KITTI_ROOT", str(tmp_path / "elsewhere"))
    exp = load_experiment(PRESETS / "kitti.yaml", root=tmp_path / "mine")
    assert [s.name for s in exp.present] == ["K05"]
    with pytest.raises(DatasetError, match="elsewhere"):  # a root that is not a folder
        load_experiment(PRESETS / "kitti.yaml")


def test_kitti_presets(tmp_path):
    for seq in ("00", "01", "07", "10"):
        make_kitti(tmp_path, seq)
    full = load_experiment(PRESETS / "kitti.yaml", root=tmp_path)
    assert [s.name for s in full.sequences] == [f"K{k:02d}" for k in range(11)]
    assert [s.name for s in full.present] == ["K00", "K01", "K07", "K10"]
    _loads_everything_planned(full, tmp_path / "out")
    ablation = load_experiment(PRESETS / "kitti_ablation.yaml", root=tmp_path)
    assert [s.name for s in ablation.sequences] == ["K01", "K03", "K05", "K07", "K09"]
    assert [s.name for s in ablation.present] == ["K01", "K07"] and ablation.tables == ("ablation",)
    jobs = _loads_everything_planned(ablation, tmp_path / "out")
    assert sorted({j.method for j in jobs}) == ["learned anisotropic", "learned constant", "learned isotropic"]


def test_tartanair_hard_preset_finds_every_environment(tmp_path):
    for env, traj in (("abandonedfactory", "P000"), ("abandonedfactory", "P011"), ("hospital", "P037")):
        make_tartanair(tmp_path, env, traj)
    make_tartanair(tmp_path / "abandonedfactory" / "Easy", "x", "P000")  # Easy/ is not Hard/
    (tmp_path / "hospital" / "Hard" / "notes").mkdir()                    # not a P0NN trajectory
    exp = load_experiment(PRESETS / "tartanair_hard.yaml", root=tmp_path)
    assert [s.name for s in exp.sequences] == ["abandonedfactory P000", "abandonedfactory P011", "hospital P037"]
    assert not exp.missing
    _loads_everything_planned(exp, tmp_path / "out")


def test_tartanair_root_without_hard_trajectories_is_listed(tmp_path, capsys):
    (tmp_path / "hospital" / "Easy" / "P000").mkdir(parents=True)
    exp = load_experiment(PRESETS / "tartanair_hard.yaml", root=tmp_path)
    assert [s.missing for s in exp.sequences] == [True]
    rc = main(["eval", str(PRESETS / "tartanair_hard.yaml"), "--root", str(tmp_path), "--out", str(tmp_path / "o"),
               "--quiet"])
    assert rc == 2 and "none of the 1 sequences exists" in capsys.readouterr().err
