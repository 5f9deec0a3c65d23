"""Synthetic sequences as `Sequence` objects: rendered on demand (`synthetic:SCENE[:frames[:seed]]`)
or read from a folder written by `write_synthetic` / `momentba synth`.

Folder layout: `images/%06d.png` (uint8 grey or RGB), `depth/%06d.png` (uint16 millimetres, 0 =
invalid; depths beyond 65.535 m are stored as 0), `labels/%06d.png` (uint8 texture class: 0 flat,
1 corner-rich, 2 edge, 3 repetitive), `groundtruth.txt` (TUM, T_wc, one line per frame),
`camera.yaml` (fx, fy, cx, cy, width, height).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Tuple

import cv2
import numpy as np

from momentba_plugin.errors import ConfigError, DatasetError
from momentba_plugin.io.base import Frame, Sequence
from momentba_plugin.io.detect import SYNTHETIC_PREFIX
from momentba_plugin.io.images import read_depth, read_image
from momentba_plugin.io.trajectory import read_tum, write_tum

log = logging.getLogger(__name__)

#: frames of `synthetic:SCENE` when the spec gives no count
DEFAULT_FRAMES = 200
DEPTH_SCALE = 1000.0  # stored units per metre (millimetres)


def parse_spec(spec: str) -> Tuple[str, int, int]:
    """'synthetic:SCENE[:frames[:seed]]' -> (scene, frames, seed); DatasetError when malformed."""
    from momentba_plugin.synth import scene_names

    if not spec.startswith(SYNTHETIC_PREFIX):
        raise DatasetError(f"synthetic spec {spec!r}: expected 'synthetic:SCENE[:frames[:seed]]'")
    parts = spec[len(SYNTHETIC_PREFIX):].split(":")
    if len(parts) > 3 or not parts[0]:
        raise DatasetError(f"synthetic spec {spec!r}: expected 'synthetic:SCENE[:frames[:seed]]'")
    scene = parts[0]
    if scene not in scene_names():
        raise DatasetError(f"synthetic spec {spec!r}: unknown scene '{scene}'; known scenes: {', '.join(scene_names())}")
    numbers = []
    for field, text, minimum in zip(("frames", "seed"), parts[1:], (1, 0)):
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise DatasetError(f"synthetic spec {spec!r}: {field} must be an integer >= {minimum}, got {text!r}")
        numbers.append(value)
    frames = numbers[0] if numbers else DEFAULT_FRAMES
    seed = numbers[1] if len(numbers) > 1 else 0
    return scene, frames, seed


def sequence_from_render(render, name: str) -> Sequence:
    """Wrap a `synth.SyntheticRender` as a Sequence whose frames are rendered when loaded."""

    def load(i: int) -> Frame:
        f = render.render(i)
        return Frame(timestamp=float(render.timestamps[i]), image=f.image, depth=f.depth, index=i, labels=f.labels)

    return Sequence(name=name, format="synthetic", camera=render.camera, timestamps=render.timestamps.copy(),
                    loader=load, groundtruth=render.T_wc.copy(),
                    extra={"scene": render.scene.name, "seed": render.seed, "motion": render.trajectory.motion})


def _frame_paths(root: Path, sub: str, n: int) -> list:
    folder = root / sub
    if not folder.is_dir():
        raise DatasetError(f"synthetic sequence {root}: folder {sub}/ not found")
    paths = [folder / f"{i:06d}.png" for i in range(n)]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        raise DatasetError(f"synthetic sequence {root}: {len(missing)} of {n} files missing in {sub}/ "
                           f"(first: {missing[0]}); groundtruth.txt has {n} poses")
    return paths


def read_labels(path) -> np.ndarray:
    """uint8 (H, W) label image; DatasetError naming the file otherwise."""
    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if labels is None or labels.dtype != np.uint8 or labels.ndim != 2:
        raise DatasetError(f"label image {path}: expected a one-channel 8-bit PNG")
    if labels.max() > 3:
        raise DatasetError(f"label image {path}: classes must be 0..3, found {int(labels.max())}")
    return labels


def load_folder(root: Path) -> Sequence:
    from momentba_plugin.geometry.camera import PinholeCamera

    for name in ("camera.yaml", "groundtruth.txt"):
        if not (root / name).is_file():
            raise DatasetError(f"synthetic sequence {root}: {name} not found")
    try:
        camera = PinholeCamera.from_yaml(root / "camera.yaml")
    except ConfigError as exc:
        raise DatasetError(str(exc)) from None
    timestamps, T_wc = read_tum(root / "groundtruth.txt")
    n = len(timestamps)
    if n == 0:
        raise DatasetError(f"synthetic sequence {root}: groundtruth.txt has no poses")
    images = _frame_paths(root, "images", n)
    load = _FolderLoader(camera, timestamps, images, _frame_paths(root, "depth", n), _frame_paths(root, "labels", n))
    return Sequence(name=root.name, format="synthetic", camera=camera, timestamps=timestamps, loader=load,
                    groundtruth=T_wc, root=str(root), image_paths=[str(p) for p in images])


class _FolderLoader:
    """`Sequence.loader` of a synthetic folder: frame i with its depth map and labels (px-aligned
    with the image), or with the image only where `depths` / `labels` are None (`images_only`)."""

    def __init__(self, camera, timestamps, images: list, depths: list | None, labels: list | None):
        self.camera, self.timestamps, self.images, self.depths, self.labels = camera, timestamps, images, depths, labels

    def images_only(self) -> "_FolderLoader":
        return _FolderLoader(self.camera, self.timestamps, self.images, None, None)

    def __call__(self, i: int) -> Frame:
        image, camera = read_image(self.images[i], grey=None), self.camera
        if image.shape[:2] != (camera.height, camera.width):
            raise DatasetError(f"image {self.images[i]} is {image.shape[1]}x{image.shape[0]} pixels but "
                               f"camera.yaml says {camera.width}x{camera.height}")
        return Frame(timestamp=float(self.timestamps[i]), image=image,
                     depth=None if self.depths is None else read_depth(self.depths[i], DEPTH_SCALE), index=i,
                     labels=None if self.labels is None else read_labels(self.labels[i]), path=str(self.images[i]))


def load_synthetic(path_or_spec: str) -> Sequence:
    """A synthetic sequence from 'synthetic:SCENE[:frames[:seed]]' (rendered lazily, frame by
    frame, with the scene's default motion) or from a folder in the layout above."""
    if str(path_or_spec).startswith(SYNTHETIC_PREFIX):
        from momentba_plugin.synth import render_sequence

        scene, frames, seed = parse_spec(str(path_or_spec))
        return sequence_from_render(render_sequence(scene, frames, seed=seed), str(path_or_spec))
    root = Path(path_or_spec)
    if not root.is_dir():
        raise DatasetError(f"synthetic sequence folder not found: {root}")
    return load_folder(root)


def depth_to_png(depth: np.ndarray) -> np.ndarray:
    """float metres -> uint16 millimetres; invalid (<= 0, non-finite) or beyond 65.535 m -> 0."""
    mm = np.rint(np.where(np.isfinite(depth), depth, 0.0) * DEPTH_SCALE)
    return np.where((mm > 0) & (mm <= 65535), mm, 0).astype(np.uint16)


def _write_png(path: Path, image: np.ndarray) -> None:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image):
        raise DatasetError(f"cannot write {path}")


def write_synthetic(render, out_dir, progress: bool = True) -> Path:
    """Render every frame of a `synth.SyntheticRender` into `out_dir` (layout above)."""
    from tqdm import tqdm

    root = Path(out_dir)
    for sub in ("images", "depth", "labels"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    render.camera.to_yaml(root / "camera.yaml")
    write_tum(root / "groundtruth.txt", render.timestamps, render.T_wc)
    for i in tqdm(range(len(render)), desc=f"render {render.scene.name}", unit="frame", disable=not progress):
        frame = render.render(i)
        _write_png(root / "images" / f"{i:06d}.png", frame.image)
        _write_png(root / "depth" / f"{i:06d}.png", depth_to_png(frame.depth))
        _write_png(root / "labels" / f"{i:06d}.png", frame.labels)
    log.info("wrote %d frames of %s to %s", len(render), render.scene.name, root)
    return root
