"""The same input on one machine gives bit-identical outputs: a short run of the learned front-end
(float32 convolutions, the compiled covariance kernel and its helper threads, two torch threads)
through `momentba run`, once in this process and once in a fresh one. Across CPUs the trajectories
differ (other instruction sets sum in other orders); that spread is what the accuracy bounds allow
for, not this test."""
import json
import subprocess
import sys

import pytest

from momentba_plugin.cli import main

pytestmark = pytest.mark.numerics

SMALL = "frontend:\n  kind: learned\n  num_features: 300\ninitializer:\n  min_matches: 60\n"
SEQUENCE = "synthetic:room:16"


def test_two_runs_of_the_same_input_are_bit_identical(tmp_path):
    cfg = tmp_path / "small.yaml"
    cfg.write_text(SMALL)
    args = ["run", SEQUENCE, "--out", None, "--config", str(cfg), "--quiet"]
    here, fresh = tmp_path / "here", tmp_path / "fresh"
    assert main([str(here) if a is None else a for a in args]) == 0
    script = "import sys; from momentba_plugin.cli import main; sys.exit(main(sys.argv[1:]))"
    subprocess.run([sys.executable, "-c", script, *[str(fresh) if a is None else a for a in args]],
                   check=True, timeout=600)
    runs = [json.loads((out / "run.json").read_text()) for out in (here, fresh)]
    assert runs[0]["frames_tracked"] >= 12 and runs[0]["keyframes"] >= 2  # measured 16 and 3: a real run
    for name in ("trajectory.txt", "keyframes.txt"):
        assert (here / name).read_bytes() == (fresh / name).read_bytes(), name
    for key in ("frame_indices", "frames_lost", "keyframes", "counters", "covariance"):
        assert runs[0].get(key) == runs[1].get(key), key


def test_run_json_names_the_code_paths(monkeypatch):
    from momentba_plugin.covariance import fastpath
    from momentba_plugin.vo.runner import versions

    if "sse2" not in fastpath.supported_instances():
        pytest.skip("the covariance kernel is not built with its SSE2 instance")
    monkeypatch.delenv(fastpath.ENV_DISABLE, raising=False)
    monkeypatch.setenv(fastpath.ENV_ISA, "sse2")
    paths = versions()["code_paths"]
    assert paths["covariance_kernel"] == "sse2" and paths[fastpath.ENV_ISA] == "sse2"
    assert paths["torch_cpu"]  # e.g. AVX2, AVX512, DEFAULT
    monkeypatch.setenv(fastpath.ENV_DISABLE, "1")
    assert versions()["code_paths"]["covariance_kernel"] == "torch"
