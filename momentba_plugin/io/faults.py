"""Faults injected into a `Sequence`, for robustness runs (eval/fault_runs.py): what a camera
driver or a recording does wrong, with the ground truth kept so the damage can be measured.

``Fault(kind, start, length)``, kinds:

- ``blackout``: frames start .. start+length-1 are black (zeros of the image's shape and dtype);
  timestamps and ground truth unchanged (the camera kept moving).
- ``freeze``: those frames repeat the image of frame start-1 (a stalled driver re-sending its
  last buffer); timestamps and ground truth keep moving.
- ``drop``: those frames are missing: the sequence has `length` frames fewer, numbered by position
  (as a folder with files missing is read), so the gap shows only in the timestamps and the
  ground truth of the frames kept.
- ``none``: the sequence unchanged (the reference run).

A corrupt file is a fault of a sequence on disk (the loader's DatasetError, skipped by the runner);
`truncate_file` makes one.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from momentba_plugin.errors import ConfigError
from momentba_plugin.io.base import Sequence

KINDS = ("none", "blackout", "freeze", "drop")


@dataclass(frozen=True)
class Fault:
    """A fault of `kind` over frames ``start .. start + length - 1`` of the original sequence."""

    kind: str
    start: int = 0
    length: int = 0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"fault kind {self.kind!r}: expected one of {', '.join(KINDS)}")
        if self.kind != "none" and not (self.start >= 1 and self.length >= 1):
            raise ConfigError(f"fault {self.kind}: start must be >= 1 and length >= 1, got start {self.start}, "
                              f"length {self.length}")

    @property
    def name(self) -> str:
        return self.kind if self.kind == "none" else f"{self.kind} {self.length}"

    def gap(self) -> tuple:
        """(first frame of the gap, first frame after it), as indices of the faulty sequence."""
        if self.kind in ("none", "drop"):
            return self.start, self.start
        return self.start, self.start + self.length

    def apply(self, seq: Sequence) -> Sequence:
        """The faulty sequence (a new Sequence; `seq` is not changed). Raises ConfigError when the
        fault does not fit in `seq`."""
        if self.kind == "none":
            return seq
        if self.start + self.length >= len(seq):
            raise ConfigError(f"fault {self.name} at frame {self.start}: the sequence '{seq.name}' has only "
                              f"{len(seq)} frames")
        hit = range(self.start, self.start + self.length)
        base = seq.loader
        name = f"{seq.name} ({self.name} at {self.start})"
        if self.kind == "drop":
            kept = np.array([i for i in range(len(seq)) if i not in hit])

            def load(i: int):
                return replace(base(int(kept[i])), index=i)

            gt = None if seq.groundtruth is None else seq.groundtruth[kept]
            return replace(seq, name=name, timestamps=np.asarray(seq.timestamps)[kept], loader=load, groundtruth=gt,
                           image_paths=None if seq.image_paths is None else [seq.image_paths[k] for k in kept])

        def load(i: int):
            frame = base(i)
            if i not in hit:
                return frame
            if self.kind == "blackout":
                return replace(frame, image=np.zeros_like(frame.image))
            return replace(frame, image=base(self.start - 1).image)  # freeze

        return replace(seq, name=name, loader=load)


def parse_fault(text: str, start: int) -> Fault:
    """'none' or 'KIND:LENGTH' (e.g. 'blackout:15') -> Fault starting at `start`."""
    kind, _, length = text.partition(":")
    if kind == "none" and not length:
        return Fault("none", start, 0)
    try:
        n = int(length)
    except ValueError:
        raise ConfigError(f"fault {text!r}: expected 'none' or KIND:LENGTH with KIND one of "
                          f"{', '.join(KINDS[1:])}") from None
    return Fault(kind, start, n)


def truncate_file(path, keep_fraction: float = 0.5) -> None:
    """Cut the file at `path` to `keep_fraction` of its bytes (a download or a copy that broke off)."""
    path = Path(path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])
