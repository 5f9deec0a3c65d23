"""Per-match statistics of covariances: trace, anisotropy, axes, entropy of P."""
from __future__ import annotations

import torch

from momentba_plugin.covariance.spectral import eigen_2x2


def entropy(P: torch.Tensor) -> torch.Tensor:
    """H(P) = -sum P log P in nats of distributions P (N, H, W) (0 log 0 = 0; P normalised here)."""
    flat = P.flatten(1)
    flat = flat / flat.sum(1, keepdim=True).clamp(min=torch.finfo(P.dtype).tiny)
    return -torch.special.xlogy(flat, flat).sum(1)


def covariance_statistics(Sigma: torch.Tensor, P: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Statistics of covariances Sigma (N, 2, 2) px^2, each an (N,) tensor.

    trace (px^2), anisotropy lambda_max / lambda_min (>= 1), lambda_max and lambda_min (px^2),
    angle of the major axis (radians from +x towards +y, in (-pi/2, pi/2]); with P (N, H, W) also
    entropy H(P) in nats.
    """
    lam1, lam2, angle = eigen_2x2(Sigma.detach())
    tiny = torch.finfo(Sigma.dtype).tiny
    out = {
        "trace": lam1 + lam2,
        "anisotropy": lam1 / lam2.clamp(min=tiny),
        "lambda_max": lam1,
        "lambda_min": lam2,
        "angle": angle,
    }
    if P is not None:
        out["entropy"] = entropy(P.detach())
    return out
