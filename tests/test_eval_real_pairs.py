"""eval/real_pair_calibration.py: held-out pairs come from the validation block only, the statistics
are the closed forms on constructed tracks, and the script runs end to end on a couple of pairs."""
import json

import numpy as np
import pytest

from conftest import load_script, procedural_frames
from momentba_plugin.train.handheld import split_frames

@pytest.fixture(scope="module")
def rp():
    return load_script("eval/real_pair_calibration.py")


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Twelve 180x240 frames of procedural texture (a stand-in for the handheld clip)."""
    return procedural_frames(tmp_path_factory.mktemp("frames"), 12, (180, 240), seed=1)


def test_pairs_are_validation_frames_and_seeded(rp, frames):
    pairs = rp.held_out_pairs(frames, 2, seed=3)
    _, val = split_frames(12)
    assert [k for k, *_ in pairs] == [val[0], val[-1]]
    again = rp.held_out_pairs(frames, 2, seed=3)
    np.testing.assert_array_equal(pairs[1][2], again[1][2])
    np.testing.assert_array_equal(pairs[1][3], again[1][3])
    assert not np.array_equal(pairs[1][3], rp.held_out_pairs(frames, 2, seed=4)[1][3])


def test_summary_is_the_closed_form_on_constructed_tracks(rp):
    """Sigma = s^2 I and e ~ N(0, s^2 I) per group: NEES ~ chi^2_2, so 95 % inside; the DAC bins
    follow s, so the Spearman is 1; invalid tracks count only in the valid fraction."""
    rng = np.random.default_rng(0)
    s = np.repeat([0.3, 0.6, 1.0, 1.5, 2.0], 400)
    e = rng.normal(0, 1, (len(s), 2)) * s[:, None]
    cov = s[:, None, None] ** 2 * np.eye(2)
    valid = np.ones(len(s), bool)
    valid[::10] = False
    out = rp.summarise([{"e": e[:1000], "cov": cov[:1000], "valid": valid[:1000]},
                        {"e": e[1000:], "cov": cov[1000:], "valid": valid[1000:]}])
    assert out["tracks"] == 2000 and out["valid"] == 1800 and out["valid_fraction"] == pytest.approx(0.9)
    q = (e[valid] ** 2).sum(1) / s[valid] ** 2
    assert out["in95"] == pytest.approx(np.mean(q <= 5.991))
    assert 0.93 < out["in95"] < 0.97
    assert out["within_3px_of_valid"] == pytest.approx(np.mean(np.linalg.norm(e[valid], axis=1) <= 3.0))
    assert out["dac_spearman"] > 0.9
    assert rp.summarise([{"e": e, "cov": cov, "valid": valid}], eig_min=0.09)["at_floor_inliers"] == pytest.approx(
        np.mean(s[valid][np.linalg.norm(e[valid], axis=1) <= 3.0] == 0.3))


def test_script_runs_on_two_pairs(rp, frames, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert rp.main(["--pairs", "2", "--features", "150", "--folder", str(frames), "--json", str(out),
                    "--trackers", "learned", "ncc"]) == 0
    report = json.loads(out.read_text())
    assert report["pairs"] == 2 and set(report["trackers"]) == {"learned", "ncc"}
    for r in report["trackers"].values():
        assert r["tracks"] > 100 and 0.3 < r["valid_fraction"] <= 1.0
        assert r["within_3px_of_valid"] > 0.8  # mild homographies of textured frames: mostly right
        assert 0.0 <= r["in95"] <= 1.0 and np.isfinite(r["nees_median"])
    assert "| learned |" in capsys.readouterr().out


def test_learned_covariance_settings_of_trained_weights_are_used(rp, tmp_path):
    """A weights folder whose training learned eig_min (not sigma_w) is run with that eig_min only;
    the shipped weights learned neither."""
    import shutil
    from importlib import resources

    import yaml
    shipped = resources.files("momentba_plugin.weights")
    assert rp.trained_covariance(None) == {}
    meta = yaml.safe_load((shipped / "descriptor_net.yaml").read_text())
    meta["training"].update(learn_eig_min=True, learn_sigma_w=False)
    meta["covariance_as_trained"] = {"tau": 0.01, "sigma_w": 11.0, "eig_min": 0.07}
    shutil.copy(shipped / "descriptor_net.pt", tmp_path / "descriptor_net.pt")
    (tmp_path / "descriptor_net.yaml").write_text(yaml.safe_dump(meta))
    assert rp.trained_covariance(tmp_path) == {"eig_min": 0.07}
