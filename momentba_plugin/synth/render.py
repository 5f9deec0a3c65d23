"""Rendering a whole sequence: scene + trajectory + camera + sensor, frame by frame on demand."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from momentba_plugin.errors import ConfigError
from momentba_plugin.geometry.camera import PinholeCamera
from momentba_plugin.synth.scenes import BUILDERS
from momentba_plugin.synth.sensor import Sensor, frame_rng
from momentba_plugin.synth.trajectories import FPS, MOTIONS, Trajectory
from momentba_plugin.synth.world import RenderedFrame, Scene


def scene_names() -> list:
    """Names accepted by `make_scene` and `render_sequence`."""
    return list(BUILDERS)


def make_scene(name: str, seed: int = 0) -> Scene:
    """Build the named scene; textures, offsets and placements follow from `seed`."""
    if name not in BUILDERS:
        raise ConfigError(f"scene '{name}': unknown; known scenes: {', '.join(BUILDERS)}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5CE7E])
    return BUILDERS[name](rng, int(seed))


@dataclass
class SyntheticRender:
    """A rendered sequence, computed lazily: `render(i)` returns frame i.

    camera: PinholeCamera (undistorted); T_wc: (N, 4, 4) camera-to-world poses at the frame
    times; timestamps: (N,) seconds. With blur = K > 1 the image of frame i is the mean of K
    views at times spread evenly over the shutter interval centred on timestamps[i] (shutter
    = fraction of the frame interval); depth and labels are those of the central pose T_wc[i].
    """

    scene: Scene
    camera: PinholeCamera
    trajectory: Trajectory
    timestamps: np.ndarray
    T_wc: np.ndarray
    sensor: Sensor
    blur: int = 0
    shutter: float = 0.5
    rgb: bool = False
    seed: int = 0

    def __post_init__(self):
        self._gains = self.sensor.gains(len(self), self.seed)
        self._falloff = self.sensor.falloff(self.camera)

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def fps(self) -> float:
        return FPS[self.trajectory.motion]

    def render(self, i: int) -> RenderedFrame:
        """Frame i: image (uint8), depth (float32 m, camera z), labels (uint8)."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range for a synthetic sequence of {len(self)} frames")
        radiance, depth, labels = self.scene.radiance(self.T_wc[i], self.camera, rgb=self.rgb)
        if self.blur > 1:
            span = self.shutter / self.fps
            times = self.timestamps[i] + span * (np.arange(self.blur) / (self.blur - 1) - 0.5)
            radiance = np.zeros_like(radiance)
            for T in self.trajectory.pose(times):
                radiance += self.scene.radiance(T, self.camera, rgb=self.rgb)[0]
            radiance /= self.blur
        image = self.sensor.expose(radiance, self._gains[i], self._falloff, frame_rng(self.seed, i, "noise"))
        return RenderedFrame(image, depth, labels)


def default_camera(width: int, height: int, fx=None, fy=None, cx=None, cy=None) -> PinholeCamera:
    """Pinhole camera with a 90 degree horizontal field of view (fx = width / 2) by default,
    principal point at the image centre ((W - 1) / 2, (H - 1) / 2)."""
    fx = width / 2.0 if fx is None else fx
    fy = fx if fy is None else fy
    cx = (width - 1) / 2.0 if cx is None else cx
    cy = (height - 1) / 2.0 if cy is None else cy
    return PinholeCamera(fx, fy, cx, cy, width, height)


def render_sequence(scene_name: str, frames: int, seed: int = 0, motion: Optional[str] = None,
                    width: int = 640, height: int = 480, fx=None, fy=None, cx=None, cy=None,
                    blur: int = 0, shutter: float = 0.5, noise_sigma: float = 1.0,
                    exposure_jitter: float = 0.02, vignetting: float = 0.1,
                    rgb: bool = False) -> SyntheticRender:
    """A synthetic sequence of `frames` frames of scene `scene_name` (see `scene_names()`).

    motion: 'handheld' | 'aggressive' | 'car' | None (the scene's default); timestamps are
    i / fps (30 Hz, car 10 Hz). blur: sub-frame samples per image (0 or 1: none). noise_sigma in
    grey levels; exposure_jitter: std of the log gain; vignetting: corner darkening fraction.
    Nothing is rendered until `render(i)` is called.
    """
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ConfigError(f"frames: expected an integer >= 1, got {frames!r}")
    if isinstance(blur, bool) or not isinstance(blur, (int, np.integer)) or blur < 0:
        raise ConfigError(f"blur: expected an integer >= 0 (sub-frame samples), got {blur!r}")
    if not 0 < shutter <= 1:
        raise ConfigError(f"shutter: expected a fraction of the frame interval in (0, 1], got {shutter}")
    for name, value in (("width", width), ("height", height)):
        if not isinstance(value, (int, np.integer)) or value < 8:
            raise ConfigError(f"{name}: expected an integer >= 8 pixels, got {value!r}")
    scene = make_scene(scene_name, seed)
    motion = scene.default_motion if motion is None else motion
    if motion not in MOTIONS:
        raise ConfigError(f"motion '{motion}': expected one of {', '.join(MOTIONS)}")
    camera = default_camera(int(width), int(height), fx, fy, cx, cy)
    timestamps = np.arange(int(frames)) / FPS[motion]
    trajectory = Trajectory(scene.space, motion, seed, duration=timestamps[-1])
    sensor = Sensor(noise_sigma, exposure_jitter, vignetting)
    return SyntheticRender(scene, camera, trajectory, timestamps, trajectory.pose(timestamps), sensor,
                           int(blur), float(shutter), bool(rgb), int(seed))
