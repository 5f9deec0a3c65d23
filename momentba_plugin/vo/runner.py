"""The run loop behind `momentba run`: frames -> VisualOdometry -> incremental outputs.

Writes into ``out``:
- ``trajectory.txt``: TUM, ``T_wc``, the sequence's own timestamps, one line per frame with a pose,
  flushed line by line (a crash keeps every pose written);
- ``keyframes.txt``: TUM, the final pose of each keyframe, written when it leaves the map (too old,
  or culled as redundant: ``counters`` ``keyframes_culled``), so not always in time order;
- ``run.json``: settings, versions, per-stage timings, frames tracked / lost (``lost_frame_indices``:
  processed frames without a pose), frames relocalised after a loss (``relocalised_frame_indices``;
  ``counters`` has ``losses``, ``relocalisations``, ``relocalisation_attempts``, ``new_maps``),
  ``frame_indices`` (the sequence index of each trajectory row), ``frames_total``, timings (``load``:
  reading the frames, on background threads when frames are prepared ahead (vo/frame_source.py,
  ``frontend.prepare_ahead``);
  ``process``: the main thread's seconds, ``prepare_wait`` (its wait for a frame read ahead)
  included, so ``fps`` = frames / process; the stage ``prepare``: the per-image work, wherever it
  ran), covariance
  statistics, the pipelined BA's worker (``mapping_worker``: start-up and transfer seconds; null when off); rewritten every
  ``config.output.json_every`` frames and at the end (atomically: a reader never sees half a file).

SIGTERM and Ctrl-C stop the loop after the current frame; the outputs are then completed as at a
normal end, with ``status`` "interrupted" (a pipelined BA still pending is applied and its worker
stopped, so the last keyframe's row is written). A frame that cannot be read is skipped and logged; its
index is listed in ``skipped_frame_indices``.
"""
from __future__ import annotations

import json
import logging
import os
import platform
import signal
import sys
import time
from pathlib import Path

import numpy as np

from momentba_plugin.errors import ConfigError
from momentba_plugin.io.trajectory import TrajectoryWriter
from momentba_plugin.vo.config import VOConfig
from momentba_plugin.vo.frame_source import FrameSource
from momentba_plugin.vo.odometry import VisualOdometry

log = logging.getLogger(__name__)


def versions() -> dict:
    """Versions of the software that produced a run."""
    import cv2

    import momentba_plugin

    out = {"momentba": momentba_plugin.__version__, "python": platform.python_version(),
           "numpy": np.__version__, "opencv": cv2.__version__}
    if "torch" in sys.modules:
        out["torch"] = sys.modules["torch"].__version__
    out["code_paths"] = code_paths()
    return out


def code_paths() -> dict:
    """The instruction-set paths the numbers came from: the covariance kernel's instance ('torch'
    where the torch code runs), torch's own CPU kernels, and the variables that lowered them
    (results differ across these in the last float32 digits; see covariance/fastpath.py)."""
    import torch

    from momentba_plugin.covariance import fastpath

    out = {"covariance_kernel": fastpath.instance() or "torch", "torch_cpu": torch.backends.cpu.get_cpu_capability()}
    for name in ("ONEDNN_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS", fastpath.ENV_ISA,
                 fastpath.ENV_DISABLE):
        if os.environ.get(name):
            out[name] = os.environ[name]
    return out


class _StopFlag:
    """Turns SIGTERM into a request to stop after the current frame (restored on exit)."""

    def __init__(self):
        self.requested = None
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGTERM, self._handle)
        except ValueError:  # not the main thread: no signal handling
            self._old = None
        return self

    def _handle(self, signum, _frame):
        self.requested = signal.Signals(signum).name

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float))
    os.replace(tmp, path)


def _sequence_rate(timestamps: np.ndarray) -> float:
    """Frames per second of the sequence from its timestamps (median interval)."""
    if len(timestamps) < 2:
        return float("nan")
    dt = np.median(np.diff(timestamps))
    return float(1.0 / dt) if dt > 0 else float("nan")


class Runner:
    """One run of `VisualOdometry` over a sequence into the folder `out`."""

    def __init__(self, sequence, out, config: VOConfig | None = None, *, max_frames=None, quiet=False,
                 settings: dict | None = None, tracker=None):
        self.sequence = sequence
        self.out = Path(out)
        self.config = config or VOConfig()
        if max_frames is not None and int(max_frames) < 1:
            raise ConfigError(f"--max-frames: expected an integer >= 1, got {max_frames}")
        self.frames_total = len(sequence) if max_frames is None else min(len(sequence), int(max_frames))
        self.quiet = quiet
        self.settings = dict(settings or {})
        self.tracker = tracker
        self.skipped: list = []
        self.processed = 0
        self.timings = {"load": 0.0, "process": 0.0, "prepare_wait": 0.0}
        self.status = "running"
        self.wall_s = 0.0

    def _summary(self, vo: VisualOdometry, keyframes_written: int) -> dict:
        idx = list(map(int, vo.frame_indices))
        done = set(idx)
        skipped = set(self.skipped)
        seen = range(self.processed_until + 1)
        lost = [i for i in seen if i not in done and i not in skipped]
        stage = {k: round(v, 4) for k, v in sorted(vo.timings.items())}
        n = max(self.processed, 1)
        rate = _sequence_rate(np.asarray(self.sequence.timestamps[: self.frames_total], float))
        fps = self.processed / self.timings["process"] if self.timings["process"] > 0 else float("nan")
        wall_fps = self.processed / self.wall_s if self.wall_s > 0 else float("nan")
        return {
            "status": self.status,
            "sequence": {"name": self.sequence.name, "format": self.sequence.format,
                         "camera": self.sequence.camera.to_dict(), "rate_hz": rate},
            "settings": {**self.settings, "config": self.config.to_dict()},
            "versions": versions(),
            "frames_total": self.frames_total,
            "frames_processed": self.processed,
            "frames_tracked": len(idx),
            "frames_lost": len(lost),
            "lost_frame_indices": lost,
            "skipped_frame_indices": sorted(skipped),
            "frames_relocalised": len(vo.relocalised_frames),
            "relocalised_frame_indices": list(map(int, vo.relocalised_frames)),
            "frame_indices": idx,
            "keyframes": keyframes_written,
            "maps": vo.maps,
            "counters": dict(vo.counters),
            "timings_s": {"total_wall": round(self.wall_s, 4),
                          **{k: round(v, 4) for k, v in self.timings.items()}, "stages": stage},
            "timings_ms_per_frame": {k: round(1000 * v / n, 3) for k, v in {**self.timings, **vo.timings}.items()},
            "fps": fps,
            "fps_with_loading": wall_fps,
            "real_time_factor": wall_fps / rate if np.isfinite(rate) else None,
            "covariance": {"mode": self.config.frontend.covariance, **vo.statistics()},
            "mapping_worker": vo.worker_report(),
        }

    def run(self) -> dict:
        """Process the frames; returns the final run.json content."""
        from tqdm import tqdm

        self.out.mkdir(parents=True, exist_ok=True)
        vo = VisualOdometry(self.sequence.camera, self.config, tracker=self.tracker)
        json_path = self.out / "run.json"
        self.processed_until = -1
        kf_count = 0
        t_start = time.perf_counter()
        show = not self.quiet and sys.stderr.isatty()
        with TrajectoryWriter(self.out / "trajectory.txt") as traj, \
                TrajectoryWriter(self.out / "keyframes.txt") as kfs, _StopFlag() as stop:

            def flush():
                nonlocal kf_count
                for _, ts, T in vo.pop_poses():
                    traj.write(ts, T)
                for _, _, ts, T in vo.pop_keyframes():
                    kfs.write(ts, T)
                    kf_count += 1

            # the VO reads the images only (no depth maps or labels: on TartanAir a depth map costs
            # about as much to read as its image)
            frames = FrameSource(self.sequence.images_only(), self.frames_total, vo.prepare,
                                 self.config.frontend.frames_ahead())
            try:
                for item in tqdm(frames, total=self.frames_total, disable=not show, unit="frame",
                                 desc="momentba run"):
                    if stop.requested:
                        break  # a frame read ahead is dropped unprocessed
                    i = item.index
                    self.timings["load"] += item.load_s
                    if item.error is not None:
                        log.warning("frame %d: unreadable, skipped (%s)", i, item.error)
                        self.skipped.append(i)
                        self.processed_until = i
                        continue
                    t0 = time.perf_counter()
                    vo.process(item.frame)
                    self.timings["process"] += item.wait_s + time.perf_counter() - t0
                    self.timings["prepare_wait"] += item.wait_s
                    self.processed += 1
                    self.processed_until = i
                    flush()
                    if self.processed % self.config.output.json_every == 0:
                        self.wall_s = time.perf_counter() - t_start
                        _write_json(json_path, self._summary(vo, kf_count))
                self.status = "interrupted" if stop.requested else "finished"
                if stop.requested:
                    log.warning("%s received: stopping after frame %d", stop.requested, self.processed_until)
            except KeyboardInterrupt:
                self.status = "interrupted"
                log.warning("interrupted: stopping after frame %d", self.processed_until)
            finally:
                frames.close()  # no frame is prepared behind vo.finish()
                try:
                    vo.finish()  # applies a pipelined BA still pending, stops its worker
                except BaseException:
                    self.status = "failed"
                    raise
                finally:
                    flush()
                    self.wall_s = time.perf_counter() - t_start
                    if self.status == "running":
                        self.status = "failed"
                    summary = self._summary(vo, kf_count)
                    _write_json(json_path, summary)
        return summary


def run_sequence(sequence, out, config: VOConfig | None = None, **kwargs) -> dict:
    """Run the VO over `sequence` into folder `out` (see `Runner`); returns run.json's content."""
    return Runner(sequence, out, config, **kwargs).run()
