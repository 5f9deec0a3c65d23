"""The moment covariance (DESIGN.md): window x softmax over the response map, second-order moment
about the match, eigenvalues clamped.

    G(x)  = exp(-||x - mu||^2 / (2 sigma_w^2))                (x, mu in full-resolution pixels)
    P(x)  = exp(C(x)/tau) G(x) / sum_Omega exp(C/tau) G        (masked cells: P = 0)
    Sigma = clamp_eig( sum_Omega P(x) (x - mu)(x - mu)^T )     (px^2)

Evaluation, in one pass over the maps: E = exp(C/tau - s) with a per-map shift s = max(C)/tau when
C/tau could overflow (the shift cancels in P, so it is exact and detached); the window is separable,
G = g_x(x) g_y(y), so every moment is one batched product  M_ab = sum_yx g_y dy^a E g_x dx^b
(a, b in 0..2) — two small `bmm`s, no (N, H, W) temporaries besides E. Each g is normalised to 1 at
the grid point nearest mu (also exact, it cancels) so a mu outside the map does not underflow.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from momentba_plugin.covariance import checks
from momentba_plugin.covariance.flags import CovFlag
from momentba_plugin.covariance.spectral import clamp_eigenvalues

#: a map is FLAT when mean_valid exp((C - max C)/tau) >= 1 - FLAT_TOL (response varies by < ~1e-6 tau)
FLAT_TOL = 1e-6
#: |max C / tau| up to which exp(C/tau) is evaluated without a per-map shift (float32 overflows at 88)
_UNSHIFTED_LIMIT = {torch.float32: 30.0, torch.float64: 300.0}


@dataclass
class MomentResult:
    """Everything one pass of the moment computation yields, per map (N maps)."""

    Sigma: torch.Tensor  #: (N, 2, 2) clamped covariance, px^2 (eig_max * I where uninformative)
    eigvals: torch.Tensor  #: (N, 2) eigenvalues of Sigma, major first, px^2
    raw: torch.Tensor  #: (N, 2, 2) unclamped second moment about mu, px^2
    mean_offset: torch.Tensor  #: (N, 2) windowed mean minus mu (x, y), px
    flags: torch.Tensor  #: (N,) int32, CovFlag bits
    entropy: torch.Tensor | None = None  #: (N,) H(P) in nats (log #valid cells for NAN/EMPTY/UNDERFLOW maps)
    P: torch.Tensor | None = None  #: (N, H, W) the normalised distribution


def masked_response(response: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """The response with cells outside `valid` set to -inf (probability 0, never the argmax)."""
    return response if valid is None else torch.where(valid, response, float("-inf"))


def moment_covariance(
    response,
    mu,
    *,
    tau,
    sigma_w=15.0,
    eig_min,
    eig_max,
    valid=None,
    cell_size=1.0,
    return_entropy=False,
    return_P=False,
    return_details=False,
):
    """Moment covariance of N response maps about the matches mu.

    response: (N, H, W) float32/float64 torch tensor, C(x) (NaN/+inf in a valid cell -> flag NAN,
    -inf -> probability 0). mu: (N, 2) in response-map cells, x = column, y = row. tau: softmax
    temperature, in response units. sigma_w: window std in full-resolution pixels. eig_min, eig_max:
    eigenvalue bounds in px^2 (0 < eig_min <= eig_max). valid: optional bool (N, H, W), False for
    cells cut by the image border. cell_size: full-resolution pixels per map cell (1 by default).

    Returns Sigma (N, 2, 2) in full-resolution px^2, differentiable in response and mu; with
    return_details (or return_entropy / return_P) a `MomentResult` that also holds the flags, the
    entropy H(P) and P itself, computed in the same pass.
    """
    response, valid = checks.response_maps(response, valid)
    mu = checks.points("mu", mu, response.shape[0], response)
    C = masked_response(response, valid)
    cmax = C.detach().flatten(1).amax(1) if C.shape[0] else C.new_zeros(0)
    res = window_moments(
        C, mu, cmax, valid,
        tau=checks.positive("tau", tau), sigma_w=checks.positive("sigma_w", sigma_w),
        eig_bounds=checks.eig_bounds(eig_min, eig_max), cell_size=checks.positive("cell_size", cell_size),
        want_entropy=return_entropy, want_P=return_P,
    )
    return res if (return_details or return_entropy or return_P) else res.Sigma


def window_moments(
    C: torch.Tensor,
    mu: torch.Tensor,
    cmax: torch.Tensor,
    valid: torch.Tensor | None,
    *,
    tau: float,
    sigma_w: float,
    eig_bounds: tuple[float, float],
    cell_size: float = 1.0,
    want_entropy: bool = False,
    want_P: bool = False,
) -> MomentResult:
    """Core of `moment_covariance` on checked arguments.

    C: (N, H, W) with masked cells already -inf; cmax: (N,) its (detached) max per map, which the
    caller usually has from the argmax step. See `moment_covariance` for the rest.
    """
    N, H, W = C.shape
    eig_min, eig_max = eig_bounds
    dtype = C.dtype

    # Maps that cannot be evaluated: a NaN/+inf (max propagates it) or no usable cell at all.
    nan_rows = torch.isnan(cmax) | (cmax == math.inf)
    empty_rows = cmax == -math.inf
    bad = nan_rows | empty_rows
    if bool(bad.any()):  # rare: neutralise those maps so no NaN reaches values or gradients
        C = C.masked_fill(bad[:, None, None], 0.0)
        cmax = cmax.masked_fill(bad, 0.0)

    # E = exp(C/tau - shift), shift only when needed (exact: it cancels in P).
    # (in place after the one allocation: the scalar multiply's backward does not need its output)
    logits = C * (1.0 / tau)
    top = cmax * (1.0 / tau)
    if N and float(top.abs().max()) > _UNSHIFTED_LIMIT.get(dtype, 30.0):
        shift = top
        logits.sub_(shift[:, None, None])
    else:
        shift = torch.zeros_like(top)
    E = logits.exp() if want_entropy else logits.exp_()

    # Separable window factors; dx, dy in full-resolution pixels, normalised to 1 nearest mu.
    dx = (torch.arange(W, dtype=dtype, device=C.device) - mu[:, 0:1]) * cell_size  # (N, W)
    dy = (torch.arange(H, dtype=dtype, device=C.device) - mu[:, 1:2]) * cell_size  # (N, H)
    dx2, dy2 = dx * dx, dy * dy
    dx2_min = dx2.detach().amin(1, keepdim=True)
    dy2_min = dy2.detach().amin(1, keepdim=True)
    inv2s2 = 1.0 / (2.0 * sigma_w * sigma_w)
    gx = torch.exp((dx2_min - dx2) * inv2s2)
    gy = torch.exp((dy2_min - dy2) * inv2s2)
    Bx = torch.stack([gx, gx * dx, gx * dx2, torch.ones_like(gx)], -1)  # (N, W, 4)
    By = torch.stack([gy, gy * dy, gy * dy2, torch.ones_like(gy)], 1)  # (N, 4, H)
    M = torch.bmm(By, torch.bmm(E, Bx))  # (N, 4, 4): M[a, b] = sum g_y dy^a E g_x dx^b

    Z = M[:, 0, 0]
    underflow = ~(torch.isfinite(Z) & (Z > torch.finfo(dtype).tiny)) & ~bad
    count = (torch.count_nonzero(valid.view(N, -1), dim=1).to(dtype) if valid is not None else torch.full_like(Z, H * W))
    e_top = torch.exp(top - shift)  # E at the maximum cell
    flat = (M[:, 3, 3] >= count * e_top * (1.0 - FLAT_TOL)) & ~bad
    broken = bad | underflow  # no distribution at all
    uninformative = broken | flat  # flat: a distribution, but the window alone shaped it
    Zs = torch.where(broken, torch.ones_like(Z), Z)

    sxx, syy, sxy = M[:, 0, 2] / Zs, M[:, 2, 0] / Zs, M[:, 1, 1] / Zs
    raw = torch.stack([sxx, sxy, sxy, syy], -1).view(N, 2, 2)
    Sigma, eig = clamp_eigenvalues(raw, eig_min, eig_max)
    big = eig_max * torch.eye(2, dtype=dtype, device=C.device)
    Sigma = torch.where(uninformative[:, None, None], big, Sigma)
    eig = torch.where(uninformative[:, None], torch.full_like(eig, eig_max), eig)

    flags = (
        flat.int() * int(CovFlag.FLAT)
        | nan_rows.int() * int(CovFlag.NAN)
        | empty_rows.int() * int(CovFlag.EMPTY)
        | underflow.int() * int(CovFlag.UNDERFLOW)
        | (eig[:, 0] >= eig_max).int() * int(CovFlag.CLAMPED_MAX)
    ).to(torch.int32)
    res = MomentResult(
        Sigma=Sigma, eigvals=eig, raw=raw,
        mean_offset=torch.stack([M[:, 0, 1] / Zs, M[:, 1, 0] / Zs], -1), flags=flags,
    )

    if want_entropy:
        # H = log Z - sum P log w, log w = logits + log g_x + log g_y  (all unnormalised, shifted)
        EA = E * torch.where(E > 0, logits, torch.zeros_like(logits))
        SA = torch.einsum("nh,nhw,nw->n", gy, EA, gx)
        H_ent = torch.log(Zs) - SA / Zs + ((sxx - dx2_min[:, 0]) + (syy - dy2_min[:, 0])) * inv2s2
        res.entropy = torch.where(broken, torch.log(count.clamp(min=1.0)), H_ent)
    if want_P:
        P = E * gy[:, :, None] * gx[:, None, :] / Zs[:, None, None]
        if bool(broken.any()):
            uniform = (valid.to(dtype) if valid is not None else torch.ones_like(E)) / count.clamp(min=1.0)[:, None, None]
            P = torch.where(broken[:, None, None], uniform, P)
        res.P = P
    return res
