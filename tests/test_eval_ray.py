"""`momentba eval --backend ray` (extra [distributed]): a local Ray with 2 CPUs runs a tiny experiment
with the numbers of the process pool, and a second run reuses the finished run folders."""
import json

import pytest

from momentba_plugin.cli import main
from momentba_plugin.errors import ConfigError

ray = pytest.importorskip("ray", reason="Ray is the optional extra [distributed]: pip install -e '.[distributed]'")

EXPERIMENT = """
sequences: [{path: "synthetic:hospital:15:0", name: tiny hospital}]
frontends: [ncc]
covariances: [constant, anisotropic]
vo_config:
  frontend: {num_features: 120}
"""
SCORES = ("frames_total", "frames_tracked", "tracked_fraction", "t_rel", "r_rel", "ate", "pairs")


def _rows(out):
    return json.loads((out / "results.json").read_text())["rows"]


def test_ray_gives_the_pool_numbers_and_resumes(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text(EXPERIMENT)
    assert main(["eval", str(path), "--out", str(tmp_path / "pool"), "--workers", "2", "--quiet", "--no-report"]) == 0
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False)
    try:
        assert main(["eval", str(path), "--out", str(tmp_path / "ray"), "--backend", "ray", "--quiet", "--no-report"]) == 0
        assert ray.is_initialized()  # a Ray the caller started is left running
        pool, on_ray = _rows(tmp_path / "pool"), _rows(tmp_path / "ray")
        assert [r["method"] for r in on_ray] == [r["method"] for r in pool] == ["ncc constant", "ncc anisotropic"]
        for a, b in zip(pool, on_ray):
            assert not b["reused"] and b["status"] == "finished" and b["r_rel"] is not None
            for key in SCORES:
                assert b[key] == pytest.approx(a[key], rel=1e-9, abs=1e-12), key
        before = {p: p.stat().st_mtime_ns for p in (tmp_path / "ray").glob("*/*/run.json")}
        assert main(["eval", str(path), "--out", str(tmp_path / "ray"), "--backend", "ray", "--quiet", "--no-report"]) == 0
        assert all(r["reused"] for r in _rows(tmp_path / "ray"))
        assert {p: p.stat().st_mtime_ns for p in (tmp_path / "ray").glob("*/*/run.json")} == before
    finally:
        ray.shutdown()


def test_address_needs_the_ray_backend():
    from momentba_plugin.evaluation.backends import run_jobs

    with pytest.raises(ConfigError, match="--address"):
        run_jobs([object()], address="auto")
