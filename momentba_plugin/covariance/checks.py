"""Argument checks shared by the covariance functions: ConfigError naming the argument."""
from __future__ import annotations

import math

import torch

from momentba_plugin.errors import ConfigError


def positive(name: str, value) -> float:
    """A finite number > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ConfigError(f"{name}: expected a finite number > 0, got {value!r}")
    return v


def eig_bounds(eig_min, eig_max) -> tuple[float, float]:
    """0 < eig_min <= eig_max, both finite (px^2)."""
    lo, hi = positive("eig_min", eig_min), positive("eig_max", eig_max)
    if lo > hi:
        raise ConfigError(f"eig_min: expected eig_min <= eig_max, got eig_min={lo} > eig_max={hi}")
    return lo, hi


def response_maps(response, valid=None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """response: floating tensor (N, H, W) with H, W >= 1; valid: None or bool (N, H, W)."""
    if not isinstance(response, torch.Tensor) or response.ndim != 3 or not response.is_floating_point():
        desc = f"{type(response).__name__} {tuple(getattr(response, 'shape', ()))} {getattr(response, 'dtype', '')}"
        raise ConfigError(f"response: expected a floating torch tensor (N, H, W), got {desc}")
    if valid is not None:
        if not isinstance(valid, torch.Tensor) or valid.shape != response.shape:
            raise ConfigError(
                f"valid: expected a bool tensor of the response's shape {tuple(response.shape)}, "
                f"got {tuple(getattr(valid, 'shape', ()))}"
            )
        valid = valid.to(device=response.device, dtype=torch.bool)
    return response, valid


def points(name: str, pts, n: int, like: torch.Tensor) -> torch.Tensor:
    """(n, 2) points as a tensor of `like`'s dtype and device."""
    pts = torch.as_tensor(pts, dtype=like.dtype, device=like.device)
    if pts.shape != (n, 2):
        raise ConfigError(f"{name}: expected shape ({n}, 2) (x = column, y = row), got {tuple(pts.shape)}")
    return pts
