"""FrameSource (vo/frame_source.py): frames in order, read and prepared ahead on one background
thread, unreadable frames passed on, errors re-raised, the thread stopped on close; and a VO run
gives the same output with the frames prepared ahead as in line."""
import threading
import time

import numpy as np
import pytest

from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.io.trajectory import read_trajectory
from momentba_plugin.vo import config_from_dict
from momentba_plugin.vo.frame_source import FrameSource
from momentba_plugin.vo.runner import run_sequence


class _Sequence:
    """Frame i is the int i; `bad` indices raise DatasetError; `reads` records (index, thread)."""

    def __init__(self, n, bad=()):
        self.n, self.bad, self.reads = n, set(bad), []

    def __getitem__(self, i):
        self.reads.append((i, threading.current_thread().name))
        if i in self.bad:
            raise DatasetError(f"frame {i}: unreadable (test)")
        return i


def test_frames_come_in_order_prepared_ahead_on_another_thread():
    seq = _Sequence(12, bad=[4])
    prepared_on = []

    def prepare(frame):
        prepared_on.append(threading.current_thread().name)
        return ("prepared", frame)

    with FrameSource(seq, 12, prepare, ahead=2) as frames:
        items = list(frames)
    assert [it.index for it in items] == list(range(12))
    assert [it.frame for it in items if it.index != 4] == [("prepared", i) for i in range(12) if i != 4]
    assert items[4].frame is None and isinstance(items[4].error, DatasetError)
    assert all(it.error is None for it in items if it.index != 4)
    main = threading.current_thread().name
    assert prepared_on and all(name != main for name in prepared_on)
    assert all(name != main for _, name in seq.reads)


def test_in_line_frames_are_the_sequence_frames_read_on_the_calling_thread():
    seq = _Sequence(5, bad=[2])
    with FrameSource(seq, 5, lambda f: pytest.fail("in line, process() prepares"), ahead=0) as frames:
        items = list(frames)
    assert [it.frame for it in items] == [0, 1, None, 3, 4] and isinstance(items[2].error, DatasetError)
    assert {name for _, name in seq.reads} == {threading.current_thread().name}
    assert all(it.wait_s == 0 for it in items)


def test_reading_stays_at_most_ahead_frames_in_front():
    seq = _Sequence(20)
    with FrameSource(seq, 20, lambda f: f, ahead=3) as frames:
        for item in frames:
            time.sleep(0.002)  # the reader runs ahead while the caller "processes"
            assert max(i for i, _ in seq.reads) <= item.index + 3


def test_an_error_of_prepare_is_raised_at_its_frame_and_close_stops_the_reader():
    seq = _Sequence(50)

    def prepare(frame):
        if frame == 3:
            raise RuntimeError("prepare failed (test)")
        return frame

    got = []
    frames = FrameSource(seq, 50, prepare, ahead=2)
    with pytest.raises(RuntimeError, match="prepare failed"):
        with frames:
            for item in frames:
                got.append(item.index)
    assert got == [0, 1, 2]
    n = len(seq.reads)
    time.sleep(0.05)
    assert len(seq.reads) == n <= 6  # nothing read after close; at most `ahead` beyond the error


@pytest.mark.parametrize("ahead", [-1, 1.5, True, "2"])
def test_a_bad_ahead_is_refused(ahead):
    with pytest.raises(ConfigError, match="prepare_ahead"):
        FrameSource(_Sequence(3), 3, lambda f: f, ahead=ahead)
    with pytest.raises(ConfigError, match="frontend.prepare_ahead"):
        config_from_dict({"frontend": {"prepare_ahead": ahead}}, "test.yaml")


def test_the_default_prepares_the_learned_network_ahead_and_the_others_in_line():
    def ahead(kind, value=None):
        return config_from_dict({"frontend": {"kind": kind, "prepare_ahead": value}}).frontend.frames_ahead()

    assert ahead("learned") == 2 and ahead("ncc") == ahead("orb") == 0
    assert ahead("ncc", 3) == 3 and ahead("learned", 0) == 0


@pytest.mark.parametrize("kind", ["ncc", "learned"])
def test_the_run_is_the_same_prepared_ahead_and_in_line(tmp_path, kind):
    """The whole VO on a rendered sequence: the trajectory, keyframes and counters do not depend on
    where the frames were prepared (the learned network runs on the background thread)."""
    from momentba_plugin.io import load_sequence

    outputs = {}
    for ahead in (0, 1, 3):
        cfg = config_from_dict({"frontend": {"kind": kind, "num_features": 300, "prepare_ahead": ahead}})
        summary = run_sequence(load_sequence("synthetic:room:25:0"), tmp_path / str(ahead), cfg, quiet=True)
        outputs[ahead] = (read_trajectory(tmp_path / str(ahead) / "trajectory.txt"), summary)
    (t0, T0), s0 = outputs[0]
    assert s0["frames_tracked"] >= 15
    for ahead in (1, 3):
        (t, T), s = outputs[ahead]
        np.testing.assert_array_equal(t, t0)
        np.testing.assert_array_equal(T, T0)
        assert s["counters"] == s0["counters"] and s["keyframes"] == s0["keyframes"]
        assert s["timings_ms_per_frame"]["prepare"] > 0


def test_sigterm_stops_a_run_with_frames_read_ahead_and_leaves_no_thread(tmp_path):
    """SIGTERM arriving while frames are read ahead (sent here by the reading thread itself at frame
    30): the runner stops after its current frame, writes a consistent run, and its reader threads
    are gone when run_sequence returns."""
    import json
    import os
    import signal

    from momentba_plugin.vo.simulation import GeometricWorld, OracleTracker, geometric_sequence

    world = GeometricWorld(60, seed=1)
    seq = geometric_sequence(world)
    base = seq.loader

    def loader(i):
        if i == 30:
            os.kill(os.getpid(), signal.SIGTERM)
        return base(i)

    seq.loader = loader
    before = {t.ident for t in threading.enumerate()}
    cfg = config_from_dict({"frontend": {"num_features": 250, "prepare_ahead": 2}})
    summary = run_sequence(seq, tmp_path, cfg, quiet=True, tracker=OracleTracker(world))
    assert summary["status"] == "interrupted"
    assert 26 <= summary["frames_processed"] <= 31  # stopped within a frame or two of the signal
    t, T = read_trajectory(tmp_path / "trajectory.txt")
    assert len(T) == summary["frames_tracked"] > 0
    assert json.loads((tmp_path / "run.json").read_text())["status"] == "interrupted"
    assert not [t for t in threading.enumerate() if t.ident not in before and t.name.startswith("momentba-prepare")]


def test_evaluation_workers_prepare_in_line():
    """`momentba eval`'s pool workers and Ray tasks (`worker_init`) get one core's share: their
    FrameSources read and prepare on the calling thread whatever `ahead` asks for."""
    import subprocess
    import sys

    code = (
        "import threading\n"
        "from momentba_plugin.evaluation.jobs import worker_init\n"
        "from momentba_plugin.vo.frame_source import FrameSource\n"
        "names = []\n"
        "class Seq:\n"
        "    def __getitem__(self, i):\n"
        "        names.append(threading.current_thread().name)\n"
        "        return i\n"
        "def items():\n"
        "    with FrameSource(Seq(), 5, lambda f: ('prepared', f), ahead=2) as frames:\n"
        "        return [item.frame for item in frames]\n"
        "assert items() == [('prepared', i) for i in range(5)] and 'MainThread' not in names, names\n"
        "names.clear()\n"
        "worker_init()\n"
        "assert items() == list(range(5)) and set(names) == {'MainThread'}, names\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
