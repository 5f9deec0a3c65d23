"""eval/epipolar_calibration.py: the epipolar geometry is the closed form on constructed cameras,
the binned ranking is right on constructed errors, and the script runs end to end on a render."""
import json

import numpy as np
import pytest

from conftest import load_script
from momentba_plugin.errors import DatasetError
from momentba_plugin.geometry.lie import se3_exp

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def ep():
    return load_script("eval/epipolar_calibration.py")


def test_points_of_the_scene_lie_on_their_epipolar_lines_and_an_offset_is_its_distance(ep):
    rng = np.random.default_rng(0)
    K = np.array([[400.0, 0, 320], [0, 410.0, 240], [0, 0, 1]])
    T_wc1 = se3_exp(np.r_[0.3, -0.1, 0.2, 0.05, 0.02, -0.03])
    T_wc2 = se3_exp(np.r_[-0.4, 0.2, 0.5, -0.02, 0.06, 0.01])
    P_w = rng.uniform([-2, -2, 4], [2, 2, 8], (50, 3))

    def project(T_wc):
        P_c = (np.linalg.inv(T_wc) @ np.c_[P_w, np.ones(50)].T)[:3].T
        x = P_c @ K.T
        return x[:, :2] / x[:, 2:]

    x1, x2 = project(T_wc1), project(T_wc2)
    F = ep.fundamental(K, T_wc1, T_wc2)
    d, n = ep.epipolar_residuals(F, x1, x2)
    np.testing.assert_allclose(d, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    offset = rng.uniform(-3, 3, 50)
    d_moved, _ = ep.epipolar_residuals(F, x1, x2 + offset[:, None] * n)
    np.testing.assert_allclose(d_moved, offset, atol=1e-9)
    along = x2 + 5.0 * np.c_[-n[:, 1], n[:, 0]]  # sliding along the line is not seen
    np.testing.assert_allclose(ep.epipolar_residuals(F, x1, along)[0], 0.0, atol=1e-9)


def test_ranking_follows_the_errors(ep):
    rng = np.random.default_rng(1)
    sigma = rng.uniform(0.3, 5.0, 4000)
    d = sigma * rng.standard_normal(4000)
    assert ep.dac_spearman(sigma, d) > 0.9
    assert abs(ep.dac_spearman(rng.permutation(sigma), d)) < 0.8
    assert np.isnan(ep.dac_spearman(sigma[:10], d[:10]))  # too few for 10 bins
    report = ep.summarise({"d": d, "sigma": sigma, "valid": np.ones(4000, bool)})
    assert abs(report["in95"] - 0.95) < 0.02


def test_script_runs_on_a_render_and_refuses_a_sequence_without_truth(ep, tmp_path, capsys):
    out = tmp_path / "e.json"
    assert ep.main(["synthetic:room:6:0", "--pairs", "2", "--features", "200", "--json", str(out)]) == 0
    report = json.loads(out.read_text())["synthetic:room:6:0"]
    assert len(report["pairs"]) == 2 and set(report["trackers"]) == {"learned", "ncc"}
    for r in report["trackers"].values():
        assert r["valid"] > 50 and r["within_3px"] > 0.8  # exact renders: the matches lie on their lines
        assert 0.0 <= r["in95"] <= 1.0
    assert "| learned |" in capsys.readouterr().out
    blank = tmp_path / "frames"
    blank.mkdir()
    with pytest.raises(DatasetError):
        ep.main([str(blank), "--pairs", "2"])
