"""`momentba synth` output on disk, `load_sequence` / `momentba info` on it, the in-memory
`synthetic:` spec, byte-identical re-renders, and clear errors."""
import filecmp

import numpy as np
import pytest

from momentba_plugin.cli import main
from momentba_plugin.errors import DatasetError
from momentba_plugin.io import load_sequence
from momentba_plugin.io.synthetic import load_synthetic, write_synthetic
from momentba_plugin.synth import render_sequence, scene_names

ARGS = ["--frames", "3", "--width", "160", "--height", "120", "--quiet"]


def test_list_prints_scene_names(capsys):
    assert main(["synth", "--list"]) == 0
    assert capsys.readouterr().out.split() == scene_names()


def test_cli_output_loads_with_load_sequence_and_info(tmp_path, capsys):
    out = tmp_path / "seq"
    assert main(["synth", "--scene", "corridor", "--out", str(out), "--seed", "4", *ARGS]) == 0
    seq = load_sequence(out)
    assert seq.format == "synthetic" and len(seq) == 3
    ref = render_sequence("corridor", 3, seed=4, width=160, height=120)
    np.testing.assert_allclose(seq.groundtruth, ref.T_wc, atol=1e-8)
    np.testing.assert_allclose(seq.timestamps, ref.timestamps, atol=1e-8)
    assert (seq.camera.fx, seq.camera.cx, seq.camera.width) == (ref.camera.fx, ref.camera.cx, 160)
    for i in range(3):
        frame, expect = seq[i], ref.render(i)
        np.testing.assert_array_equal(frame.image, expect.image)
        np.testing.assert_array_equal(frame.labels, expect.labels)
        np.testing.assert_allclose(frame.depth, expect.depth, atol=0.5e-3 + 1e-6)  # millimetre storage
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "synthetic" in text and "160x120" in text
    images_only = seq.images_only()  # what the VO reads: the same images, no depth maps or labels
    for i in range(3):
        frame = images_only[i]
        np.testing.assert_array_equal(frame.image, seq[i].image)
        assert frame.depth is None and frame.labels is None and frame.path == seq[i].path
    assert seq[0].depth is not None  # the sequence itself is unchanged


def test_same_seed_same_bytes(tmp_path):
    for name in ("a", "b"):
        assert main(["synth", "--scene", "boxes", "--out", str(tmp_path / name), "--blur", "2", *ARGS]) == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 2 + 3 * 3
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "a", tmp_path / "b", [str(f) for f in files], shallow=False)
    assert not mismatch and not errors
    other = render_sequence("boxes", 3, seed=1, width=160, height=120).render(1).image
    assert not np.array_equal(other, load_sequence(tmp_path / "a")[1].image)  # the seed matters


def test_in_memory_spec():
    seq = load_sequence("synthetic:hospital:4:2")
    assert seq.format == "synthetic" and len(seq) == 4 and seq.groundtruth.shape == (4, 4, 4)
    frame = seq[3]
    assert frame.image.shape == (480, 640) and frame.image.dtype == np.uint8
    assert frame.depth.dtype == np.float32 and (frame.depth > 0).all()
    assert frame.labels.dtype == np.uint8 and set(np.unique(frame.labels)) <= {0, 1, 2, 3}
    assert len(load_sequence("synthetic:room")) == 200


@pytest.mark.parametrize("spec,message", [
    ("synthetic:moon", "unknown scene 'moon'; known scenes: room"),
    ("synthetic:room:0", "frames must be an integer >= 1"),
    ("synthetic:room:ten", "frames must be an integer >= 1"),
    ("synthetic:room:5:-1", "seed must be an integer >= 0"),
    ("synthetic:room:5:1:2", "expected 'synthetic:SCENE"),
])
def test_bad_specs(spec, message):
    with pytest.raises(DatasetError, match=message):
        load_synthetic(spec)


def test_broken_folders(tmp_path):
    render = render_sequence("office", 2, width=64, height=48)
    root = write_synthetic(render, tmp_path / "s", progress=False)
    (root / "labels" / "000001.png").unlink()
    with pytest.raises(DatasetError, match=r"1 of 2 files missing in labels/ \(first: 000001.png\)"):
        load_synthetic(str(root))
    with pytest.raises(DatasetError, match="not found"):
        load_synthetic(str(tmp_path / "nowhere"))
    (root / "camera.yaml").write_text("fx: 1\n")
    with pytest.raises(DatasetError, match="camera.yaml"):
        load_synthetic(str(root))


def test_cli_needs_scene_frames_out(capsys):
    assert main(["synth", "--scene", "room"]) == 2
    assert "missing --frames, --out" in capsys.readouterr().err
