"""The moment covariance (DESIGN.md): window x softmax over the response map, second-order moment
about the match, eigenvalues clamped.

    G(x)  = exp(-||x - mu||^2 / (2 sigma_w^2))                (x, mu in full-resolution pixels)
    P(x)  = exp(C(x)/tau) G(x) / sum_Omega exp(C/tau) G        (masked cells: P = 0)
    Sigma = clamp_eig( sum_Omega P(x) (x - mu)(x - mu)^T )     (px^2)

Evaluation, in passes over the (N, H, W) maps (besides the argmax of the peak step):
  1. logits = C/tau - max C/tau: one fused scale-and-shift (`torch.add` with alpha); the shift
     cancels in P, so it is exact, and keeps every E <= 1;
  2. the logits clamped in place at `logit_floor` (about -69 in float32): exp of anything lower is
     (nearly) subnormal, and subnormal E costs ~20x in both exp and the products below;
  3. masked cells set to -inf (only when a mask is given); then E = exp_ in place;
  4. every moment from two batched products: the window is separable, G = g_x(x) g_y(y), so
     M_ab = sum_y g_y dy^a (sum_x E g_x dx^b)  (a, b in 0..2), contracted over rows first
     (B_y (N, 3, H) @ E, then @ B_x^T), the cheaper order for MKL on CPU.
Without autograd (and when neither the entropy nor P is asked for) passes 1-4 run on blocks of
`CHUNK_CELLS` cells (77 41x41 maps, 0.5 MB in float32) in one reused buffer, so passes 2-4 read the
L2 cache instead of memory (1000 NCC maps, one thread: 3.12 -> 2.95 ms for the whole step, an
early measurement; a modest gain, as the passes are not only memory-bound). Each g is normalised to 1
at the grid point nearest mu (exact, it cancels) so a mu outside the map does not underflow. Rare
maps (NaN, empty, possibly flat) are handled on the side, never in the main passes.

Compiled fast path: where `fastpath.eligible` (kernel built, CPU float32 contiguous maps, no
autograd, neither entropy nor P asked for), `compiled_step` runs all of the above, and the peak
step, per map in one C pass (`_fastpeaks.c`); this torch code is its reference.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

from momentba_plugin.covariance import checks, fastpath, spectral
from momentba_plugin.covariance.flags import CovFlag
from momentba_plugin.covariance.peak import argmax_2d
from momentba_plugin.covariance.spectral import clamp_eigenvalues

#: a map is FLAT when its valid cells span less than FLAT_TOL * tau in response (E >= 1 - 1e-6 everywhere)
FLAT_TOL = 1e-6
#: exp(logit) is clamped from below at E_floor = tiny * exp(_FLOOR_MARGIN) (about 1e-30 in float32): a
#: subnormal E, or a subnormal product with the window in the moments, costs ~20x more on x86
_FLOOR_MARGIN = 18.0
#: sampling stride (cells) of the cheap test that picks the maps which may be flat
_FLAT_PROBE_STRIDE = 8
#: cells per block of the cache-blocked passes (float32: 0.5 MB; the block and its source fit a 2 MB L2)
CHUNK_CELLS = 1 << 17
#: CovFlag bit of each column of the flag matrix in `window_moments`
_FLAG_BITS = torch.tensor([CovFlag.FLAT, CovFlag.NAN, CovFlag.EMPTY, CovFlag.UNDERFLOW, CovFlag.CLAMPED_MAX], dtype=torch.int32)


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
    res = window_moments(
        response, mu, None, valid,
        tau=checks.positive("tau", tau), sigma_w=checks.positive("sigma_w", sigma_w),
        eig_bounds=checks.eig_bounds(eig_min, eig_max), cell_size=checks.positive("cell_size", cell_size),
        want_entropy=return_entropy, want_P=return_P,
    )
    return res if (return_details or return_entropy or return_P) else res.Sigma


def outside_to_neg_inf(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """x with the cells outside `valid` set to -inf (in place, through numpy, when x is a CPU buffer
    that autograd does not track: about 3x faster than torch's masked_fill_ there)."""
    if x.requires_grad or x.device.type != "cpu":
        return torch.where(valid, x, float("-inf"))
    np.copyto(x.numpy(), -np.inf, where=~valid.numpy())
    return x


def window_moments(
    C: torch.Tensor,
    mu: torch.Tensor,
    cmax: torch.Tensor | None,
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

    C: (N, H, W) response (cells outside `valid` may hold anything); cmax: (N,) its detached
    maximum over the valid cells (`peak.argmax_2d`, which the caller has from the peak step), or None
    to have it found here (the compiled route finds it itself). See `moment_covariance` for the rest.
    """
    if not (want_entropy or want_P):
        fast = compiled_step(C, valid, mu, tau=tau, sigma_w=sigma_w, eig_bounds=eig_bounds, cell_size=cell_size)
        if fast is not None:
            return fast[1]
    if cmax is None:
        _, cmax = argmax_2d(C, valid)
    N, H, W = C.shape
    eig_min, eig_max = eig_bounds
    dtype, device = C.dtype, C.device

    # Maps that cannot be evaluated: a NaN/+inf in a valid cell, or no valid cell at all.
    nan_rows = torch.isnan(cmax) | (cmax == math.inf)
    empty_rows = cmax == -math.inf
    bad = nan_rows | empty_rows
    if bool(bad.any()):  # rare: neutralise those maps so no NaN reaches values or gradients
        C = C.masked_fill(bad[:, None, None], 0.0)
        cmax = cmax.masked_fill(bad, 0.0)

    # Separable window: rows g_a of B (N, 2, 3, K), axis 0 = x (columns), 1 = y (rows), K = max(W, H).
    inv2s2 = 1.0 / (2.0 * sigma_w * sigma_w)
    B, d2_near = window_basis(mu, (W, H), cell_size, inv2s2)
    By, Bx = B[:, 1, :, :H], B[:, 0, :, :W]

    # E = exp(C/tau - cmax/tau) in [E_floor, 1], 0 outside valid; M (N, 3, 3): M[a, b] = sum g_y dy^a E g_x dx^b.
    floor = logit_floor(dtype)
    tracked = torch.is_grad_enabled() and (C.requires_grad or B.requires_grad)
    if tracked or want_entropy or want_P:
        logits, E = exp_logits(C, cmax, valid, 1.0 / tau, floor, keep_logits=want_entropy)
        M = torch.bmm(torch.bmm(By, E), Bx.transpose(1, 2))
    else:
        M = blocked_moments(C, cmax, valid, By, Bx, 1.0 / tau, floor)

    Z = M[:, 0, 0]
    underflow = ~(Z > math.exp(floor) * H * W) & ~bad  # no more mass than floored cells make (or NaN)
    flat = flat_maps(C, cmax, valid, tau) & ~bad & ~underflow
    broken = bad | underflow  # no distribution at all
    uninformative = broken | flat  # flat: a distribution, but the window alone shaped it
    Zs = Z.masked_fill(broken, 1.0)

    moments = M.reshape(N, 9) / Zs[:, None]  # flat index 3a + b
    raw = moments[:, (2, 4, 4, 6)].reshape(N, 2, 2)  # [[xx, xy], [xy, yy]]
    Sigma, eig = clamp_eigenvalues(raw, eig_min, eig_max)
    Sigma = torch.where(uninformative[:, None, None], eig_max * torch.eye(2, dtype=dtype, device=device), Sigma)
    eig = eig.masked_fill(uninformative[:, None], eig_max)

    bits = torch.stack([flat, nan_rows, empty_rows, underflow, eig[:, 0] >= eig_max], 1)
    flags = (bits.to(torch.int32) * _FLAG_BITS.to(device)).sum(1, dtype=torch.int32)
    res = MomentResult(Sigma=Sigma, eigvals=eig, raw=raw, mean_offset=moments[:, 1:4:2], flags=flags)

    if want_entropy or want_P:
        count = (valid.flatten(1).sum(1).to(dtype) if valid is not None else torch.full_like(Z, H * W)).clamp(min=1.0)
    if want_entropy:
        # H = log Z - sum P log w, log w = logits + log g_x + log g_y  (all unnormalised, shifted)
        EA = E * torch.where(E > 0, logits, torch.zeros_like(logits))
        SA = torch.einsum("nh,nhw,nw->n", By[:, 0], EA, Bx[:, 0])
        H_ent = torch.log(Zs) - SA / Zs + (moments[:, 2] + moments[:, 6] - d2_near.sum(1)) * inv2s2
        res.entropy = torch.where(broken, torch.log(count), H_ent)
    if want_P:
        P = E * By[:, 0, :, None] * Bx[:, 0, None, :] / Zs[:, None, None]
        if bool(broken.any()):
            uniform = (valid.to(dtype) if valid is not None else torch.ones_like(E)) / count[:, None, None]
            P = torch.where(broken[:, None, None], uniform, P)
        res.P = P
    return res


def compiled_step(C, valid, mu, *, tau: float, sigma_w: float, eig_bounds: tuple[float, float],
                  cell_size: float = 1.0):
    """`window_moments` (no entropy, no P) through the compiled kernel, or None where
    `fastpath.eligible` says no. mu None: the kernel also locates the peaks (`peak.subpixel_peak`)
    in the same pass. Returns (located, MomentResult), located = (mu (N, 2), peak (N,),
    BORDER_PEAK flags (N,) int32) or None when mu was given."""
    if not fastpath.eligible(C, valid, mu):
        return None
    _, H, W = C.shape
    params = kernel_params(tau, sigma_w, eig_bounds, cell_size, H, W)
    mode = fastpath.MOMENTS | (fastpath.LOCATE if mu is None else 0)
    out = fastpath.covariance(C, valid, mode, params, mu)
    located = (out["mu"], out["peak"], out["peak_flags"]) if mu is None else None
    res = MomentResult(Sigma=out["Sigma"], eigvals=out["eigvals"], raw=out["raw"],
                       mean_offset=out["mean_offset"], flags=out["flags"])
    return located, res


@functools.lru_cache(maxsize=64)
def kernel_params(tau: float, sigma_w: float, eig_bounds: tuple[float, float], cell_size: float,
                  H: int, W: int) -> fastpath.KernelParams:
    """The compiled kernel's scalars for float32 maps of H x W cells (the constants of `window_moments`)."""
    floor = logit_floor(torch.float32)
    return fastpath.KernelParams(
        inv_tau=1.0 / tau, floor=floor, flat_span=FLAT_TOL * tau, z_min=math.exp(floor) * H * W,
        inv2s2=1.0 / (2.0 * sigma_w * sigma_w), cell_size=cell_size, eig_min=eig_bounds[0], eig_max=eig_bounds[1],
        rel_degenerate=spectral._REL_DEGENERATE, tiny=float(torch.finfo(torch.float32).tiny),
    )


def exp_logits(C, cmax, valid, inv_tau: float, floor: float, keep_logits: bool = False, out=None):
    """(logits, E) of maps C (n, H, W): logits = max(C/tau - cmax/tau, floor), -inf outside `valid`;
    E = exp(logits), in place of the logits unless keep_logits.
    out: optional buffer (n, H, W) for the logits (no autograd then). In place after the one
    allocation: neither the add's nor the clamp's backward needs its output."""
    shift = (cmax * -inv_tau)[:, None, None]
    logits = torch.add(shift, C, alpha=inv_tau) if out is None else torch.add(shift, C, alpha=inv_tau, out=out)
    logits = logits.clamp_(min=floor)
    if valid is not None:
        logits = outside_to_neg_inf(logits, valid)
    return logits, (logits.exp() if keep_logits else logits.exp_())


def blocked_moments(C, cmax, valid, By, Bx, inv_tau: float, floor: float) -> torch.Tensor:
    """M (N, 3, 3) = By E Bx^T of `exp_logits`, computed on blocks of CHUNK_CELLS cells in one reused
    buffer, so that the clamp, mask, exp and product passes stay in cache. No autograd."""
    N, H, W = C.shape
    step = max(1, CHUNK_CELLS // max(H * W, 1))
    buf = torch.empty((min(step, N), H, W), dtype=C.dtype, device=C.device)
    rows = torch.empty((min(step, N), By.shape[1], W), dtype=C.dtype, device=C.device)
    M = torch.empty((N, By.shape[1], Bx.shape[1]), dtype=C.dtype, device=C.device)
    BxT = Bx.transpose(1, 2)
    for a in range(0, N, step):
        b = min(a + step, N)
        n = b - a
        _, E = exp_logits(C[a:b], cmax[a:b], None if valid is None else valid[a:b], inv_tau, floor, out=buf[:n])
        torch.bmm(torch.bmm(By[a:b], E, out=rows[:n]), BxT[a:b], out=M[a:b])
    return M


def logit_floor(dtype: torch.dtype) -> float:
    """Smallest logit C/tau - max C/tau evaluated: log(tiny) + _FLOOR_MARGIN (about -69 in float32, -690
    in float64). Cells below it weigh E_floor instead of less; their share of any moment is below
    H W E_floor / Z (< 1e-25 for a 41x41 map whose peak lies in the window)."""
    return math.log(torch.finfo(dtype).tiny) + _FLOOR_MARGIN


def window_basis(mu: torch.Tensor, size: tuple[int, int], cell_size: float, inv2s2: float):
    """The separable window's factors for both axes: B (N, 2, 3, K) with rows (g, g d, g d^2) along
    x (axis 0, first W cells valid) and y (axis 1, first H), K = max(W, H); d = (cell - mu) * cell_size
    in full-resolution px, g = exp((d_near^2 - d^2) / (2 sigma_w^2)), 1 at the grid cell nearest mu.
    Also d_near^2 (N, 2). mu: (N, 2) (x, y) cells; size: (W, H)."""
    K = max(size)
    last = torch.tensor(size, dtype=mu.dtype, device=mu.device) - 1.0
    mu_d = mu.detach()
    d2_near = ((torch.minimum(mu_d.round().clamp(min=0.0), last) - mu_d) * cell_size) ** 2
    d = torch.arange(K, dtype=mu.dtype, device=mu.device) - mu[:, :, None]  # (N, 2, K)
    if cell_size != 1.0:
        d = d * cell_size
    g = torch.addcmul(d2_near[:, :, None] * inv2s2, d, d, value=-inv2s2).exp_()
    gd = g * d
    return torch.stack([g, gd, gd * d], 2), d2_near


def flat_maps(C: torch.Tensor, cmax: torch.Tensor, valid: torch.Tensor | None, tau: float) -> torch.Tensor:
    """(N,) bool: the valid cells of the map span less than FLAT_TOL * tau (no information in it).

    A flat map has C within 1e-3 tau of cmax at every valid cell (E >= 1 - 1e-3), so a coarse probe
    (every `_FLAT_PROBE_STRIDE`-th row and column) rules out almost every textured map for the cost
    of a few small ops; only the maps that pass it are checked exactly.
    """
    s = _FLAT_PROBE_STRIDE
    probe = C.detach()[:, ::s, ::s]
    if valid is not None:
        probe = torch.where(valid[:, ::s, ::s], probe, cmax[:, None, None])
    maybe = (cmax - probe.flatten(1).amin(1)) <= 1e-3 * tau
    flat = torch.zeros_like(maybe)
    if bool(maybe.any()):
        rows = maybe.nonzero()[:, 0]
        Cr = C.detach()[rows].reshape(len(rows), -1)
        if valid is not None:
            Cr = torch.where(valid[rows].reshape(len(rows), -1), Cr, cmax[rows, None])
        flat[rows] = (cmax[rows] - Cr.amin(1)) < FLAT_TOL * tau
    return flat
