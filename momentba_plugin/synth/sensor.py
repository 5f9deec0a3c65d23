"""Camera sensor effects applied to an ideal linear image: exposure/gain changes, vignetting,
Gaussian read noise, 8-bit quantisation. All randomness comes from (seed, frame index)."""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from momentba_plugin.errors import ConfigError


def frame_rng(seed: int, index: int, purpose: str) -> np.random.Generator:
    """Generator that depends only on (seed, frame index, purpose)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(index), zlib.crc32(purpose.encode())])


@dataclass
class Sensor:
    """noise_sigma: std of additive Gaussian noise in grey levels (of 255); exposure_jitter: std of
    the log gain, which drifts smoothly over frames (auto-exposure hunting); vignetting: relative
    darkening at the image corners, falloff 1 - vignetting * (r / r_corner)^2."""

    noise_sigma: float = 0.0
    exposure_jitter: float = 0.0
    vignetting: float = 0.0

    def __post_init__(self):
        for name in ("noise_sigma", "exposure_jitter", "vignetting"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ConfigError(f"{name}: expected a finite number >= 0, got {value}")
        if self.vignetting >= 1:
            raise ConfigError(f"vignetting: expected a number in [0, 1), got {self.vignetting}")

    def gains(self, frames: int, seed: int) -> np.ndarray:
        """(frames,) multiplicative gains exp(jitter * g_i), g smooth in i with unit std."""
        if self.exposure_jitter == 0:
            return np.ones(frames)
        rng = frame_rng(seed, 0, "exposure")
        i = np.arange(frames)[:, None]
        waves = np.sin(2 * np.pi * rng.uniform(0.005, 0.05, 4) * i + rng.uniform(0, 2 * np.pi, 4)).sum(1)
        return np.exp(self.exposure_jitter * waves / np.sqrt(2.0))  # sum of 4 unit sines has std sqrt(2)

    def falloff(self, camera) -> np.ndarray:
        """(H, W) float32 vignetting factor about the principal point."""
        u = np.arange(camera.width) - camera.cx
        v = np.arange(camera.height) - camera.cy
        r2 = u[None, :] ** 2 + v[:, None] ** 2
        corner = max(camera.cx, camera.width - 1 - camera.cx) ** 2 + max(camera.cy, camera.height - 1 - camera.cy) ** 2
        return (1.0 - self.vignetting * r2 / corner).astype(np.float32)

    def expose(self, radiance: np.ndarray, gain: float, falloff: np.ndarray, rng) -> np.ndarray:
        """uint8 image from a linear [0, 1] image (H, W) or (H, W, 3)."""
        value = radiance * np.float32(255.0 * gain)
        if self.vignetting:
            value *= falloff if value.ndim == 2 else falloff[..., None]
        if self.noise_sigma:
            value += rng.standard_normal(value.shape, dtype=np.float32) * np.float32(self.noise_sigma)
        return np.clip(np.rint(value), 0, 255).astype(np.uint8)
