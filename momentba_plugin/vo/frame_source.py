"""The frames of a run, read and prepared in order, optionally ahead on background threads.

    with FrameSource(sequence, n, vo.prepare, ahead=1) as frames:
        for item in frames:          # ReadFrame, in index order 0 .. n-1
            if item.error is None:
                vo.process(item.frame)   # a PreparedFrame (ahead) or the Frame (in line)

With ``ahead`` >= 1, frames i+1 .. i+ahead are read from the sequence and passed through `prepare`
(`VisualOdometry.prepare`: grey conversion, pyramid, the learned network) on ``ahead`` background
threads, one frame each, while the caller processes frame i. The network and OpenCV's image reading
release the GIL, so on two cores the per-image work leaves the main thread's path: with one thread
it is off the path while it takes less time than the rest of a frame; with two, two frames'
networks share the core the main thread leaves idle (docs/vo.md "Speed"). ``ahead`` = 0 reads and
prepares each frame in line, when it is asked for. Either way the frames and what `prepare` made
of them are the same, so a run's output does not depend on ``ahead`` (tests/test_vo_frame_source.py).

A frame that cannot be read (DatasetError, OSError, ValueError from the sequence) comes as a
ReadFrame with ``error`` set and the frames after it still come. Other exceptions, raised by the
reading or by `prepare`, are re-raised in the caller's thread at that frame. Leaving the block
(normally, on an exception or on Ctrl-C) cancels the frames not started and waits for those
being prepared, so no thread touches the tracker afterwards.
"""
from __future__ import annotations

import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Optional

from momentba_plugin.errors import ConfigError, DatasetError

#: what a sequence raises for a frame that cannot be read (the frame is skipped, the run goes on)
UNREADABLE = (DatasetError, OSError, ValueError)
#: set by `prepare_in_line_here`: every FrameSource of this process reads and prepares in line
_in_line_here = False


def prepare_in_line_here() -> None:
    """Make every FrameSource of this process read and prepare its frames in line (ahead 0),
    whatever the config asks for. For processes that are given one core's share (the pool workers
    and Ray tasks of `momentba eval`, `evaluation.jobs.worker_init`): threads ahead would only
    oversubscribe the cores and keep a malloc arena each. The output does not change."""
    global _in_line_here
    _in_line_here = True


@dataclass
class ReadFrame:
    """Frame `index` of the sequence. ``frame``: what `prepare` made of it when read ahead, the
    sequence's `Frame` itself when read in line (`process` prepares it then), None when unreadable;
    ``error``: why it could not be read (None when read); ``load_s``: seconds spent reading it;
    ``wait_s``: seconds the caller waited for it to be read and prepared ahead (0 in line)."""

    index: int
    frame: object = None
    error: Optional[BaseException] = None
    load_s: float = 0.0
    wait_s: float = 0.0


class FrameSource:
    """Frames 0 .. count-1 of `sequence` (a `__getitem__` by index), each passed through `prepare`,
    with up to `ahead` of them read and prepared ahead on `ahead` background threads (see the
    module docstring). Use it as a context manager, which stops the threads."""

    def __init__(self, sequence, count: int, prepare: Callable, ahead: int = 1):
        if isinstance(ahead, bool) or not isinstance(ahead, int) or ahead < 0:
            raise ConfigError(f"frontend.prepare_ahead: expected an integer >= 0, got {ahead!r}")
        ahead = 0 if _in_line_here else ahead
        self.sequence, self.count, self.prepare, self.ahead = sequence, int(count), prepare, ahead
        self._pool = ThreadPoolExecutor(ahead, thread_name_prefix="momentba-prepare") if ahead else None
        self._queued: deque = deque()  # futures of the frames read ahead, in index order
        self._next = 0                 # the next index to queue

    def _read(self, i: int, prepare: bool) -> ReadFrame:
        t0 = time.perf_counter()
        try:
            frame = self.sequence[i]
        except UNREADABLE as exc:
            return ReadFrame(i, error=exc, load_s=time.perf_counter() - t0)
        load_s = time.perf_counter() - t0
        return ReadFrame(i, self.prepare(frame) if prepare else frame, load_s=load_s)

    def _fill(self) -> None:
        while self._next < self.count and len(self._queued) < self.ahead:
            self._queued.append(self._pool.submit(self._read, self._next, True))
            self._next += 1

    def __iter__(self):
        if self._pool is None:
            for i in range(self.count):
                yield self._read(i, False)  # the caller's `process` prepares it, as it does a Frame
            return
        self._fill()
        while self._queued:
            future = self._queued.popleft()
            t0 = time.perf_counter()
            item = future.result()  # re-raises what the reading thread raised
            item.wait_s = time.perf_counter() - t0
            self._fill()  # the next frame starts before the caller processes this one
            yield item

    def close(self) -> None:
        """Cancel the frames not started and wait for those being read (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._queued.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
