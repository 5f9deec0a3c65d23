"""The VO on the shared real clips (slow: minutes each on two cores). Ground truth from the
datasets; the KITTI bound is half the OpenCV two-view reference's r_rel on the same clip
(0.090 deg/frame measured by eval/opencv_vo_reference.py)."""
import pytest

from conftest import data_path
from momentba_plugin.io import load_sequence
from momentba_plugin.vo import VOConfig
from momentba_plugin.vo.evaluation import evaluate_run
from momentba_plugin.vo.runner import run_sequence

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("frontend", ["ncc", "orb", "learned"])
def test_euroc_stationary_clip_does_not_initialise(tmp_path, frontend):
    seq = load_sequence(data_path("euroc_V1_01_micro"))
    # ORB's octave-quantised keypoints and mismatches once faked 1.15 deg of parallax (54 frames "tracked")
    summary = run_sequence(seq, tmp_path, VOConfig().with_frontend(frontend), quiet=True)
    # the drone stands still (<= 3.4 mm): no two-view initialisation may pass the parallax test
    assert summary["frames_tracked"] == 0 and summary["maps"] == []
    assert summary["counters"]["init_attempts"] > 50
    assert summary["frames_lost"] == len(seq)


def test_kitti_s1_tracked_and_twice_as_accurate_as_opencv(tmp_path):
    seq = load_sequence(data_path("kitti_odometry"))
    run_sequence(seq, tmp_path, VOConfig(), quiet=True)
    r = evaluate_run(seq, tmp_path)
    assert r["tracked_fraction"] >= 0.95
    # ncc anisotropic (the default) measured 0.0418 deg/frame with AVX2 and 0.0418 under make test-isa's
    # SSE-only settings (7e-10 apart; TartanAir P000 cells moved by <= 1.4e-4 relative), so the bound's
    # 7.7 % headroom is not spent by the instruction set; another CPU was reported 6.7 % off on TartanAir
    assert r["r_rel"] < 0.5 * 0.090


@pytest.mark.parametrize("frontend", ["ncc", "learned"])
def test_tartanair_p000_tracked_and_twice_as_accurate_as_opencv(tmp_path, frontend):
    seq = load_sequence(data_path("tartanair_hospital_P000"))
    run_sequence(seq, tmp_path, VOConfig().with_frontend(frontend), quiet=True)
    r = evaluate_run(seq, tmp_path)
    # anisotropic, seeds 0-2: ncc 184/189 frames, r_rel 0.112 +- 0.043 deg/frame, learned 184/189,
    # 0.089 +- 0.002 (docs/results.md); the SSE-only settings moved them by <= 1.4e-4 relative
    # (docs/testing.md). OpenCV's two-view reference gets 0.868 on this clip, ORB-SLAM-style ORB 1.07
    assert r["tracked_fraction"] >= 0.9
    assert r["r_rel"] < 0.5 * 0.868
