"""Real frames as training textures: homography pairs cut from an unlabelled image folder (the
handheld phone clip, `../shared/data/handheld_unlabelled/images/`), with a fixed validation split.

A pair is a random crop of one real frame warped twice by random homographies (`pairs.homography_pair`,
so the truth p_A -> p_B is exact whatever the content), then augmented per image: a centred linear
motion blur (`pairs.motion_blur`, up to `blur_px` px, with probability `blur_prob`) and the usual
gain / offset / gamma / Gaussian blur / noise (`pairs.photometric`). Deterministic in the generator.

Validation split (`split_frames`): the last `VALIDATION_FRACTION` of the frames, in time order, as one
contiguous block, and the `GUARD_FRAMES` frames just before it used by neither side. Not every k-th
frame: at ~8 Hz neighbouring frames are near-duplicates (the same view, a few pixels apart), so an
interleaved split would validate on frames whose twins were trained on and measure memory, not
generalisation. A block held out at the end sees the same room (the clip revisits its desks, door and
keyboards) from other viewpoints, under other blur, which is the question asked of a tracker.
For the shipped clip (472 frames): training 0-383, guard 384-391, validation 392-471.
"""
from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from momentba_plugin.errors import ConfigError
from momentba_plugin.train.pairs import Pair, homography_pair, motion_blur, photometric

#: share of the frames (the last ones, in time order, rounded down) held out for validation
VALIDATION_FRACTION = 0.17
#: frames between the training and the validation block used by neither (about 1 s at ~8 Hz)
GUARD_FRAMES = 8
#: margin (px) around the output crop cut from the frame, room for the homographies to look into
MARGIN = 32


def split_frames(n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """(training indices, validation indices) of a clip of n_frames frames (see the module docstring)."""
    n_val = int(math.floor(VALIDATION_FRACTION * n_frames))
    n_train = n_frames - n_val - GUARD_FRAMES
    if n_val < 1 or n_train < 1:
        raise ConfigError(f"real-image folder: {n_frames} frames are too few for a training / validation "
                          f"split (need at least {GUARD_FRAMES + 2})")
    return np.arange(n_train), np.arange(n_frames - n_val, n_frames)


class RealFrames:
    """The grey frames of an image folder (`*.png`, sorted by name), read on first use and kept as uint8."""

    def __init__(self, folder):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ConfigError(f"real_images: folder {self.folder} does not exist (the handheld frames are in "
                              f"../shared/data/handheld_unlabelled/images)")
        self.paths = sorted(self.folder.glob("*.png"))
        if not self.paths:
            raise ConfigError(f"real_images: no *.png frames in {self.folder}")
        self.train, self.validation = split_frames(len(self.paths))
        self._read = lru_cache(maxsize=None)(self._load)

    def _load(self, index: int) -> np.ndarray:
        img = cv2.imread(str(self.paths[index]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ConfigError(f"real_images: cannot read {self.paths[index]} as an image")
        return img

    def frame(self, index: int) -> np.ndarray:
        """Frame `index` as float32 (H, W) in [0, 1]."""
        return self._read(int(index)).astype(np.float32) / 255.0


def real_augment(rng, img, blur_px: float, blur_prob: float):
    """Motion blur (probability blur_prob, up to blur_px px) then `photometric`; one image."""
    if rng.uniform() < blur_prob:
        img = motion_blur(rng, img, blur_px)
    return photometric(rng, img)


def real_pair(rng, frames: RealFrames, indices, out_shape, n_points, *, blur_px=9.0, blur_prob=0.5,
              border=4) -> Pair:
    """A homography pair of size out_shape (h, w) from a random crop of a random frame among `indices`."""
    h, w = out_shape
    img = frames.frame(indices[int(rng.integers(len(indices)))])
    ch, cw = min(h + 2 * MARGIN, img.shape[0]), min(w + 2 * MARGIN, img.shape[1])
    if ch < h or cw < w:
        raise ConfigError(f"real_images: frames of {img.shape} are smaller than the training crop {out_shape}")
    y0 = int(rng.integers(0, img.shape[0] - ch + 1))
    x0 = int(rng.integers(0, img.shape[1] - cw + 1))
    return homography_pair(rng, img[y0:y0 + ch, x0:x0 + cw], out_shape, n_points, border=border,
                           augment=lambda r, im: real_augment(r, im, blur_px, blur_prob))
