"""The `Sequence` and `Frame` types every dataset loader returns.

A sequence is a list of frames with one camera. Images are loaded lazily, one frame at a
time, so a long sequence costs no memory until it is iterated. Ground truth, when present,
is `T_wc` (camera to world, 4x4 float64) aligned one-to-one with the frames; frames without
a ground-truth pose carry NaN rows and are counted by `groundtruth_valid`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Iterator, Optional, Sequence as TypingSequence

import numpy as np


@dataclass
class Frame:
    """One image of a sequence.

    timestamp: seconds (float). image: uint8, (H, W) grey or (H, W, 3) RGB.
    depth: float32 metres (H, W), 0 where invalid, or None. labels: uint8 texture class
    (synthetic only: 0 flat, 1 corner-rich, 2 edge, 3 repetitive) or None. index: position
    in the sequence.
    """

    timestamp: float
    image: np.ndarray
    depth: Optional[np.ndarray] = None
    index: int = 0
    labels: Optional[np.ndarray] = None
    path: Optional[str] = None


@dataclass
class Sequence:
    """A loaded dataset sequence.

    `loader(i)` returns the `Frame` at index i (reading files only then). `groundtruth` is
    (N, 4, 4) `T_wc` with NaN for frames that have none, or None when the dataset has no
    ground truth at all.
    """

    name: str
    format: str
    camera: "object"  # momentba_plugin.geometry.camera.PinholeCamera
    timestamps: np.ndarray
    loader: Callable[[int], Frame]
    groundtruth: Optional[np.ndarray] = None
    root: Optional[str] = None
    image_paths: Optional[TypingSequence[str]] = None
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} out of range for sequence '{self.name}' with {n} frames")
        return self.loader(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.loader(i)

    def images_only(self) -> "Sequence":
        """This sequence with frames that carry their image only (depth and labels None), for a
        consumer that reads nothing else, as the VO: a TartanAir depth map takes about as long to
        read as its image. A loader that reads more than the image from disk has an
        ``images_only()`` method giving the loader that does not (`io.images.FrameReader`, the
        synthetic folders'); any other loader is kept, and its frames come complete."""
        make = getattr(self.loader, "images_only", None)
        return self if make is None else replace(self, loader=make())

    @property
    def groundtruth_valid(self) -> np.ndarray:
        """(N,) bool: frames that have a finite ground-truth pose."""
        if self.groundtruth is None:
            return np.zeros(len(self), dtype=bool)
        return np.isfinite(self.groundtruth.reshape(len(self), -1)).all(axis=1)
