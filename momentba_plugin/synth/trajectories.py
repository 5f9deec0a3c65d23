"""Camera trajectories as smooth functions of time, confined to a scene's camera space.

A trajectory maps times (seconds) to `T_wc` (camera to world, 4x4). The camera centre is a sum of
sinusoids whose amplitudes sum to the half-extent of the camera-space box along each axis, so it
can never leave the box, whatever the duration; orientation is yaw / pitch / roll about the
world z-up frame (yaw 0 looks along +x), also sums of sinusoids. Being continuous in time, a
trajectory gives exact sub-frame poses for motion blur.

Motions:
- handheld: slow walking (~0.3 m/s), slow look-around sweeps, a little hand shake.
- aggressive: 2.5x faster translation and fast, large rotations (up to ~3 rad/s; pitch
  +-30 deg, roll +-20 deg), in the spirit of TartanAir 'Hard'.
- car: constant forward speed along the box's longest horizontal axis (at most 8 m/s, slower
  when the sequence is long so that it covers at most 70% of the axis), small lateral sway, heading along the motion.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from momentba_plugin.errors import ConfigError
from momentba_plugin.synth.world import CameraSpace

MOTIONS = ("handheld", "aggressive", "car")
#: frames per second of each motion (car like KITTI's 10 Hz, the others like a 30 Hz camera)
FPS = {"handheld": 30.0, "aggressive": 30.0, "car": 10.0}
#: amplitude of the hand shake / vehicle vibration: metres, radians
SHAKE_M, SHAKE_RAD = 0.002, 0.003
#: fraction of the camera space's long axis a car trajectory drives
CAR_COVERAGE = 0.7


def rotation_from_ypr(yaw, pitch, roll) -> np.ndarray:
    """(N, 3, 3) R_wc: camera z along the heading (yaw about world z, pitch up), x right, y down,
    then rolled about the optical axis."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    f = np.stack([cp * cy, cp * sy, sp], -1)
    r = np.stack([sy, -cy, np.zeros_like(yaw)], -1)  # f x up, normalised (horizontal)
    d = np.cross(f, r)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r, d = cr * r + sr * d, -sr * r + cr * d
    return np.stack([r, d, f], axis=-1)


@dataclass
class _Waves:
    """sum_k a_k sin(2 pi f_k t + phi_k) for D independent channels; a: (D, K)."""

    amplitude: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray

    @classmethod
    def random(cls, rng, channels, count, f_lo, f_hi, total=1.0):
        a = rng.uniform(0.5, 1.0, (channels, count))
        a = a / a.sum(1, keepdims=True) * np.reshape(total, (-1, 1))
        return cls(a, rng.uniform(f_lo, f_hi, (channels, count)), rng.uniform(0, 2 * np.pi, (channels, count)))

    def __call__(self, t) -> np.ndarray:
        """(N, D) values at times t (N,)."""
        arg = 2 * np.pi * self.frequency[None] * t[:, None, None] + self.phase[None]
        return (self.amplitude[None] * np.sin(arg)).sum(-1)


class Trajectory:
    """Smooth camera motion in a camera space. `pose(t)` -> (N, 4, 4) T_wc for times t (s)."""

    def __init__(self, space: CameraSpace, motion: str, seed: int, duration: float):
        if motion not in MOTIONS:
            raise ConfigError(f"motion '{motion}': expected one of {', '.join(MOTIONS)}")
        self.space, self.motion, self.duration = space, motion, float(duration)
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(motion.encode())])
        lo, hi = np.asarray(space.lo, float), np.asarray(space.hi, float)
        self.centre, self.half = (lo + hi) / 2, (hi - lo) / 2
        fast = 2.5 if motion == "aggressive" else 1.0
        # translation: speed along an axis is at most sum 2 pi f a; the random phases make the
        # typical speed about a third of that, ~0.3 m/s (slow walking) for handheld
        speeds = np.array([0.8, 0.8, 0.15]) * fast
        f_base = speeds / (2 * np.pi * np.maximum(self.half, 1e-3))
        self._pos = _Waves.random(rng, 3, 3, 0.0, 1.0)
        self._pos.frequency = f_base[:, None] * rng.uniform(0.5, 1.2, (3, 3))
        self._shake = _Waves.random(rng, 6, 3, 1.0, 3.0, total=[SHAKE_M] * 3 + [SHAKE_RAD] * 3)
        if motion == "aggressive":
            self._rot = _Waves.random(rng, 3, 3, 0.15, 0.6, total=[1.5, 0.5, 0.35])
        else:
            self._rot = _Waves.random(rng, 3, 3, 0.02, 0.08, total=[space.yaw_amplitude, 0.2, 0.05])
        if motion == "car":
            self._car_setup(rng)

    def _car_setup(self, rng):
        axis = int(np.argmax(self.half[:2]))
        self._axis = np.eye(3)[axis]
        self._lateral = np.cross(UP_AXIS, self._axis)
        self._length = 2 * (self.half[axis] - SHAKE_M)
        # drive the first CAR_COVERAGE of the axis, so the camera never ends facing the end wall
        self._speed = min(8.0, CAR_COVERAGE * self._length / max(self.duration, 1e-6))
        self._start = self.centre - self._axis * (self.half[axis] - SHAKE_M)
        sway = min(0.15, float(self.half @ np.abs(self._lateral)) - SHAKE_M)
        self._sway = _Waves.random(rng, 3, 2, 0.05, 0.15, total=[sway, 0.015, 0.02])  # lateral m, pitch, yaw rad
        self._yaw = float(np.arctan2(self._axis[1], self._axis[0]))

    def pose(self, t) -> np.ndarray:
        """(N, 4, 4) float64 T_wc at times t (seconds, array-like)."""
        t = np.atleast_1d(np.asarray(t, float))
        shake = self._shake(t)
        if self.motion == "car":
            sway = self._sway(t)
            along = np.clip(self._speed * t, 0.0, self._length)
            p = self._start + along[:, None] * self._axis + sway[:, :1] * self._lateral
            yaw, pitch, roll = self._yaw + sway[:, 2], sway[:, 1], 0.3 * sway[:, 1]
        else:
            p = self.centre + (self.half - SHAKE_M) * self._pos(t)
            rot = self._rot(t)
            yaw = self.space.yaw0 + self.space.yaw_drift * t + rot[:, 0]
            pitch, roll = rot[:, 1], rot[:, 2]
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = rotation_from_ypr(yaw + shake[:, 3], pitch + shake[:, 4], roll + shake[:, 5])
        T[:, :3, 3] = p + shake[:, :3]
        return T


UP_AXIS = np.array([0.0, 0.0, 1.0])
