"""Argument checks shared by the covariance functions: ConfigError naming the argument."""
from __future__ import annotations

import torch

from momentba_plugin import checks
from momentba_plugin.errors import ConfigError


def positive(name: str, value) -> float:
    """A finite number > 0."""
    return checks.number(value, name, error=ConfigError, minimum=0.0, strict=True)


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
    if response.shape[0] and min(response.shape[1:]) < 1:
        raise ConfigError(f"response: expected maps of at least 1 x 1 cells, got shape {tuple(response.shape)}")
    if valid is not None:
        if not isinstance(valid, torch.Tensor) or valid.shape != response.shape or valid.is_floating_point() \
                or valid.is_complex():
            raise ConfigError(
                f"valid: expected a bool tensor of the response's shape {tuple(response.shape)}, "
                f"got {type(valid).__name__} {tuple(getattr(valid, 'shape', ()))} {getattr(valid, 'dtype', '')}"
            )
        valid = valid.to(device=response.device, dtype=torch.bool)
    return response, valid


def points(name: str, pts, n: int, like: torch.Tensor) -> torch.Tensor:
    """(n, 2) finite real points (x = column, y = row) as a tensor of `like`'s dtype and device."""
    return checks.real_tensor(pts, name, (2,), error=ConfigError, like=like, n=n)
