"""Closed-form spectral functions of batched symmetric 2x2 matrices (no `torch.linalg.eigh`).

For S = [[a, b], [b, c]] write m = (a+c)/2, r = sqrt(((a-c)/2)^2 + b^2) and the traceless part
D = S - m I, so the eigenvalues are m +- r and the projector on the major axis is (I + D/r)/2.
A spectral function f applied to S is then

    f(S) = (f(m+r) + f(m-r))/2 * I  +  (f(m+r) - f(m-r)) / (2 r) * D.

The divided difference (f(m+r) - f(m-r)) / (2 r) tends to f'(m) as r -> 0; below a small relative
radius the formula switches to f'(m), so value *and* gradient stay finite when the eigenvalues
coincide (where `eigh`'s backward divides by their difference). The switch costs nothing in
accuracy: the two branches differ by O(r) only when a clamp bound lies inside [m-r, m+r].
"""
from __future__ import annotations

from typing import Callable

import torch

#: relative eigenvalue gap below which the degenerate (r -> 0) branch is used
_REL_DEGENERATE = 1e-5


def spectral_map(
    S: torch.Tensor,
    fn: Callable[[torch.Tensor], torch.Tensor],
    dfn: Callable[[torch.Tensor], torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply an elementwise eigenvalue function to symmetric 2x2 matrices.

    S: (..., 2, 2) symmetric (only the mean of the off-diagonals is used). fn: eigenvalue map,
    dfn: its derivative (used when the two eigenvalues coincide). Returns (f(S) (..., 2, 2),
    eigenvalues of f(S) (..., 2) as (f(lambda_major), f(lambda_minor))). Differentiable.
    """
    a = S[..., 0, 0]
    c = S[..., 1, 1]
    b = 0.5 * (S[..., 0, 1] + S[..., 1, 0])
    m = 0.5 * (a + c)
    h = 0.5 * (a - c)
    q = h * h + b * b
    thresh = (_REL_DEGENERATE * (m.abs() + torch.finfo(S.dtype).tiny)) ** 2
    separated = q > thresh
    r = torch.sqrt(torch.where(separated, q, torch.ones_like(q)))  # safe sqrt: no inf gradient at 0
    f1 = fn(m + r)
    f2 = fn(m - r)
    slope = torch.where(separated, (f1 - f2) / (2.0 * r), dfn(m))
    mean_f = torch.where(separated, 0.5 * (f1 + f2), fn(m))
    out_a = mean_f + slope * h
    out_c = mean_f - slope * h
    out_b = slope * b
    out = torch.stack([out_a, out_b, out_b, out_c], -1).view(*out_a.shape, 2, 2)
    eig = torch.stack([torch.where(separated, f1, mean_f), torch.where(separated, f2, mean_f)], -1)
    return out, eig


def clamp_eigenvalues(S: torch.Tensor, eig_min: float, eig_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Clamp the eigenvalues of symmetric 2x2 matrices S (..., 2, 2) to [eig_min, eig_max].

    Returns (rebuilt matrices, clamped eigenvalues (..., 2), major first). Symmetric by
    construction, SPD when eig_min > 0; differentiable (gradient 0 where a bound is active).
    """

    def fn(lam):
        return lam.clamp(eig_min, eig_max)

    def dfn(lam):
        return ((lam > eig_min) & (lam < eig_max)).to(lam.dtype)

    return spectral_map(S, fn, dfn)


def clamped_inverse(M: torch.Tensor, scale: float, eig_min: float, eig_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """scale * M^-1 for symmetric PSD 2x2 M, eigenvalues of the result clamped to [eig_min, eig_max].

    Singular M (zero eigenvalue) gives eig_max along that axis, never inf. Returns (matrices,
    eigenvalues (..., 2) of the result, major first).
    """
    lo = scale / eig_max  # eigenvalues of M below lo map to eig_max
    hi = scale / eig_min

    def fn(mu):
        return scale / mu.clamp(lo, hi)

    def dfn(mu):
        inside = (mu > lo) & (mu < hi)
        return torch.where(inside, -scale / mu.clamp(lo, hi) ** 2, torch.zeros_like(mu))

    out, eig = spectral_map(M, fn, dfn)
    return out, eig.flip(-1)


def eigen_2x2(S: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eigenvalues (major, minor) and the major-axis angle (radians, from +x towards +y) of S (..., 2, 2).

    Not meant for gradients (the angle is undefined for isotropic S; it is 0 there).
    """
    a = S[..., 0, 0]
    c = S[..., 1, 1]
    b = 0.5 * (S[..., 0, 1] + S[..., 1, 0])
    m = 0.5 * (a + c)
    r = torch.sqrt(0.25 * (a - c) ** 2 + b * b)
    angle = 0.5 * torch.atan2(2.0 * b, a - c)
    return m + r, m - r, angle
