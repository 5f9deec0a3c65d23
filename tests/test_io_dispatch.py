"""load_sequence hands synthetic specs and synthetic folders to io.synthetic.load_synthetic."""
import sys
import types

import pytest

from momentba_plugin.errors import ConfigError
from momentba_plugin.io import FORMATS, load_sequence


@pytest.fixture
def fake_synthetic(monkeypatch):
    """Stand-in for momentba_plugin.io.synthetic that records what it was asked to load."""
    calls = []
    module = types.ModuleType("momentba_plugin.io.synthetic")

    def load_synthetic(path_or_spec: str):
        calls.append(path_or_spec)
        return "sequence"

    module.load_synthetic = load_synthetic
    monkeypatch.setitem(sys.modules, "momentba_plugin.io.synthetic", module)
    return calls


def test_spec_goes_to_load_synthetic(fake_synthetic):
    assert load_sequence("synthetic:corridor:12") == "sequence"
    assert fake_synthetic == ["synthetic:corridor:12"]


def test_synthetic_folder_goes_to_load_synthetic(fake_synthetic, tmp_path):
    for name in ("images", "labels", "depth"):
        (tmp_path / name).mkdir()
    (tmp_path / "camera.yaml").write_text("fx: 1\n")
    (tmp_path / "groundtruth.txt").write_text("")
    load_sequence(tmp_path)
    assert fake_synthetic == [str(tmp_path)]


def test_options_the_loader_does_not_take(fake_synthetic):
    with pytest.raises(ConfigError, match=r"option\(s\) grey not accepted by the synthetic loader"):
        load_sequence("synthetic:corridor", grey=True)


def test_formats():
    assert FORMATS == ("euroc", "tartanair", "kitti", "tum", "folder", "synthetic")
