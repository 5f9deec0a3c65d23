"""Moment covariance: closed-form Gaussian cases, equivariance, clamp, degenerate maps, gradients."""
import math

import numpy as np
import pytest
import torch

from momentba_plugin.covariance import (
    CovFlag,
    clamp_eigenvalues,
    covariance_from_response,
    moment_covariance,
    subpixel_peak,
)
from momentba_plugin.errors import ConfigError

H = W = 41
SIGMA_W = 15.0
WIDE = dict(eig_min=1e-4, eig_max=1e4)


def grid(h=H, w=W, dtype=torch.float64):
    y, x = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    return torch.stack([x, y], -1)  # (h, w, 2), (x, y)


def random_spd(rng, lo, hi):
    """Random 2x2 SPD with eigenvalues in [lo, hi] and a random orientation (float64 numpy)."""
    th = rng.uniform(0, np.pi)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return R @ np.diag(rng.uniform(lo, hi, 2)) @ R.T


def log_gaussian_maps(ms, Ss, dtype=torch.float64):
    """response = log N(x; m, S) (up to a constant, which the softmax ignores), one map per (m, S)."""
    X = grid(dtype=dtype)
    maps = []
    for m, S in zip(ms, Ss):
        d = X - torch.as_tensor(m, dtype=dtype)
        Si = torch.as_tensor(np.linalg.inv(S), dtype=dtype)
        maps.append(-0.5 * torch.einsum("hwi,ij,hwj->hw", d, Si, d))
    return torch.stack(maps)


def windowed_gaussian(m, S, mu):
    """Closed form of the moments of N(x; m, S) * G(x; mu, sigma_w^2 I): (Sigma_w, mean m')."""
    Si = np.linalg.inv(S)
    Sw = np.linalg.inv(Si + np.eye(2) / SIGMA_W**2)
    mp = Sw @ (Si @ np.asarray(m) + np.asarray(mu) / SIGMA_W**2)
    return Sw, mp


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_gaussian_response_gives_closed_form_product_covariance(rng):
    ms = [np.array([20.0, 20.0]) + rng.uniform(-3, 3, 2) for _ in range(6)]  # off-grid centres
    Ss = [random_spd(rng, 1.0, 9.0) for _ in range(6)]  # anisotropic, up to 3:1 in std
    Sigma = moment_covariance(log_gaussian_maps(ms, Ss), torch.tensor(np.array(ms)), tau=1.0, sigma_w=SIGMA_W, **WIDE)
    for k in range(6):
        expected, _ = windowed_gaussian(ms[k], Ss[k], ms[k])
        np.testing.assert_allclose(Sigma[k].numpy(), expected, rtol=1e-6, atol=1e-7)


def test_moments_about_another_point_add_the_mean_offset(rng):
    ms = [np.array([20.0, 20.0]) + rng.uniform(-3, 3, 2) for _ in range(4)]
    Ss = [random_spd(rng, 1.0, 9.0) for _ in range(4)]
    mus = [m + rng.uniform(-2, 2, 2) for m in ms]
    res = moment_covariance(log_gaussian_maps(ms, Ss), torch.tensor(np.array(mus)), tau=1.0, sigma_w=SIGMA_W,
                            return_details=True, **WIDE)
    for k in range(4):
        Sw, mp = windowed_gaussian(ms[k], Ss[k], mus[k])
        d = mp - mus[k]
        np.testing.assert_allclose(res.Sigma[k].numpy(), Sw + np.outer(d, d), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(res.mean_offset[k].numpy(), d, atol=1e-7)


def brute_force(C, mu, tau, valid=None):
    """DESIGN.md's formulas written out directly in numpy float64: (P, Sigma unclamped, entropy)."""
    C = C.numpy().astype(np.float64)
    n, h, w = C.shape
    ys, xs = np.mgrid[0:h, 0:w]
    out = []
    for i in range(n):
        dx, dy = xs - mu[i, 0], ys - mu[i, 1]
        L = C[i] / tau - (dx**2 + dy**2) / (2 * SIGMA_W**2)
        if valid is not None:
            L = np.where(valid[i].numpy(), L, -np.inf)
        P = np.exp(L - L.max())
        P /= P.sum()
        S = np.array([[np.sum(P * dx * dx), np.sum(P * dx * dy)], [np.sum(P * dx * dy), np.sum(P * dy * dy)]])
        Hn = -np.sum(P[P > 0] * np.log(P[P > 0]))
        out.append((P, S, Hn))
    return out


@pytest.mark.parametrize("tau", [0.02, 0.3])  # 0.02 exercises the shifted exponent path
def test_matches_direct_formula_including_P_and_entropy(rng, tau):
    C = torch.tensor(rng.uniform(-1, 1, (5, 21, 25)))
    mu = torch.tensor(rng.uniform(2, 18, (5, 2)))
    res = moment_covariance(C, mu, tau=tau, sigma_w=SIGMA_W, return_P=True, return_entropy=True, **WIDE)
    for i, (P, S, Hn) in enumerate(brute_force(C, mu.numpy(), tau)):
        np.testing.assert_allclose(res.P[i].numpy(), P, atol=1e-12)
        np.testing.assert_allclose(res.raw[i].numpy(), S, rtol=1e-9, atol=1e-12)
        assert res.entropy[i].item() == pytest.approx(Hn, rel=1e-9)


def test_rot90_of_response_rotates_sigma(rng):
    ms = [np.array([20.0, 20.0]) + rng.uniform(-4, 4, 2) for _ in range(5)]
    Ss = [random_spd(rng, 0.5, 6.0) for _ in range(5)]
    C = log_gaussian_maps(ms, Ss) + torch.tensor(rng.normal(0, 0.05, (5, H, W)))
    kw = dict(tau=0.5, sigma_w=SIGMA_W, **WIDE)
    a = covariance_from_response(C, **kw)
    b = covariance_from_response(torch.rot90(C, 1, dims=(1, 2)), **kw)
    # rot90 (k=1) sends cell (x, y) to (y, W-1-x): linear part R = [[0, 1], [-1, 0]]
    R = torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(b.mu, torch.stack([a.mu[:, 1], W - 1 - a.mu[:, 0]], -1))
    torch.testing.assert_close(b.Sigma, R @ a.Sigma @ R.T)
    assert (a.Sigma[:, 0, 1].abs() > 1e-3).all()  # really anisotropic and tilted


def test_clamp_bounds_eigenvalues_keeps_symmetry_and_eigenvectors(rng):
    S = np.stack([random_spd(rng, 1e-3, 1e3) for _ in range(200)])
    out, eig = clamp_eigenvalues(torch.tensor(S), 0.05, 50.0)
    out = out.numpy()
    lam, V = np.linalg.eigh(S)  # independent reference
    expected = np.einsum("nij,nj,nkj->nik", V, np.clip(lam, 0.05, 50.0), V)
    np.testing.assert_allclose(out, expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(out, np.swapaxes(out, 1, 2))
    got = np.linalg.eigvalsh(out)
    assert got.min() >= 0.05 * (1 - 1e-9) and got.max() <= 50.0 * (1 + 1e-9)
    np.testing.assert_allclose(np.sort(eig.numpy(), 1), got, rtol=1e-9)


def test_clamp_gradient_finite_at_coincident_eigenvalues():
    for value in (2.0, 0.01, 80.0):  # inside, below, above [0.05, 50]
        S = (value * torch.eye(2, dtype=torch.float64)).requires_grad_(True)
        out, _ = clamp_eigenvalues(S, 0.05, 50.0)
        (g,) = torch.autograd.grad((out * torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)).sum(), S)
        assert torch.isfinite(g).all()
        inside = 0.05 < value < 50.0
        # inside the bounds the clamp is the identity map, outside a constant
        expected = torch.tensor([[1.0, 2.5], [2.5, 4.0]], dtype=torch.float64) if inside else torch.zeros(2, 2, dtype=torch.float64)
        torch.testing.assert_close(g, expected)


def test_flat_nan_and_empty_maps_give_eig_max_and_a_flag(rng):
    C = torch.tensor(rng.uniform(-1, 1, (4, H, W)))
    C[0] = 0.3  # flat
    C[1, 5, 7] = float("nan")
    C[2, 30, 2] = float("inf")
    valid = torch.ones(4, H, W, dtype=torch.bool)
    valid[3] = False  # entirely cut by the border
    C = C.requires_grad_(True)
    res = covariance_from_response(C, tau=0.05, eig_min=0.01, eig_max=64.0, valid=valid, return_entropy=True)
    for k, flag in enumerate([CovFlag.FLAT, CovFlag.NAN, CovFlag.NAN, CovFlag.EMPTY]):
        assert res.flags[k] & flag, (k, int(res.flags[k]))
        torch.testing.assert_close(res.Sigma[k], 64.0 * torch.eye(2, dtype=torch.float64))
    for t in (res.Sigma, res.mu, res.entropy):
        assert torch.isfinite(t).all()
    res.Sigma.sum().backward()
    assert torch.isfinite(C.grad).all()


def test_degenerate_rows_do_not_change_the_others(rng):
    C = torch.tensor(rng.uniform(-1, 1, (3, H, W)))
    alone = covariance_from_response(C[2:], tau=0.05, eig_min=0.01, eig_max=64.0)
    C[0] = float("nan")
    C[1] = 1.0
    together = covariance_from_response(C, tau=0.05, eig_min=0.01, eig_max=64.0)
    torch.testing.assert_close(together.Sigma[2:], alone.Sigma)
    assert together.flags[2] == alone.flags[0]


def test_border_mask_equals_cropped_map(rng):
    C = torch.tensor(rng.uniform(-1, 1, (3, H, W)))
    mu = torch.tensor([[25.3, 20.1], [30.0, 12.5], [22.2, 33.3]], dtype=torch.float64)
    valid = torch.ones(3, H, W, dtype=torch.bool)
    valid[:, :, :10] = False  # left 10 columns outside the image
    C_masked = C.clone()
    C_masked[~valid] = float("nan")  # whatever lies there must not matter
    a = moment_covariance(C_masked, mu, tau=0.1, valid=valid, **WIDE)
    b = moment_covariance(C[:, :, 10:], mu - torch.tensor([10.0, 0.0], dtype=torch.float64), tau=0.1, **WIDE)
    torch.testing.assert_close(a, b)


def test_subpixel_fit_is_exact_for_a_sampled_quadratic(rng):
    n = 20
    m = torch.tensor(rng.integers(3, 37, (n, 2)) + rng.uniform(-0.45, 0.45, (n, 2)))
    A = torch.tensor(np.stack([random_spd(rng, 0.2, 2.0) for _ in range(n)]))
    A[:, 0, 1] = A[:, 1, 0] = 0.3 * A[:, 0, 1]  # keep the argmax cell the one nearest m
    d = grid()[None] - m[:, None, None, :]
    C = 5.0 - torch.einsum("nhwi,nij,nhwj->nhw", d, A, d)
    mu, peak, flags = subpixel_peak(C)
    torch.testing.assert_close(mu, m, rtol=0, atol=1e-10)
    assert (flags == 0).all()


def test_subpixel_fit_of_float32_maps_near_the_largest_float(rng):
    # the fit is scale-invariant: a quadratic scaled to ~3e38 has the same peak as the unscaled one
    # (its float32 products would overflow to inf / inf = NaN)
    m = torch.tensor([[20.3, 18.8]], dtype=torch.float64)
    d = grid()[None] - m[:, None, None, :]
    C = 1.0 - 0.01 * (d * d).sum(-1)
    mu, _, flags = subpixel_peak((C * 3e38).float())
    torch.testing.assert_close(mu, subpixel_peak(C.float())[0], rtol=0, atol=1e-5)
    assert torch.isfinite(mu).all() and (flags == 0).all()


def test_subpixel_on_a_ridge_refines_only_across_it():
    # a ridge along x (no curvature in x): y refined exactly, x stays at the integer argmax
    X = grid()
    C = -((X[..., 1] - 17.3) ** 2) + 1e-3 * -(X[..., 0] - 20.0).abs()  # tiny tie-break, linear in |x|
    mu, _, _ = subpixel_peak(C[None])
    assert mu[0, 1].item() == pytest.approx(17.3, abs=1e-9)
    assert mu[0, 0].item() == pytest.approx(20.0, abs=0.5)


def test_peak_on_the_map_edge_is_flagged():
    C = torch.zeros(1, H, W, dtype=torch.float64)
    C[0, 10, 0] = 1.0
    res = covariance_from_response(C, tau=0.1, **WIDE)
    assert res.flags[0] & CovFlag.BORDER_PEAK
    torch.testing.assert_close(res.mu[0], torch.tensor([0.0, 10.0], dtype=torch.float64))


def test_gradcheck_moment_covariance(rng):
    C = torch.tensor(rng.normal(0, 0.3, (3, 9, 11)), requires_grad=True)
    mu = torch.tensor(rng.uniform(3, 7, (3, 2)), requires_grad=True)
    f = lambda C, mu: moment_covariance(C, mu, tau=0.4, sigma_w=3.0, **WIDE)  # noqa: E731
    assert torch.autograd.gradcheck(f, (C, mu))


def test_gradcheck_through_the_subpixel_peak(rng):
    ms = [np.array([5.2, 4.7]), np.array([4.6, 5.4])]
    Ss = [random_spd(rng, 1.0, 4.0) for _ in range(2)]
    X = grid(11, 11)
    maps = [-0.5 * torch.einsum("hwi,ij,hwj->hw", X - torch.tensor(m), torch.tensor(np.linalg.inv(S)), X - torch.tensor(m))
            for m, S in zip(ms, Ss)]
    C = (torch.stack(maps) + torch.tensor(rng.normal(0, 0.01, (2, 11, 11)))).requires_grad_(True)
    f = lambda C: covariance_from_response(C, tau=1.0, sigma_w=4.0, **WIDE).Sigma  # noqa: E731
    assert torch.autograd.gradcheck(f, (C,), fast_mode=True)


def test_float32_agrees_with_float64(rng):
    C = torch.tensor(rng.uniform(-1, 1, (50, H, W)))
    r64 = covariance_from_response(C, tau=0.03, eig_min=0.01, eig_max=100.0)
    r32 = covariance_from_response(C.float(), tau=0.03, eig_min=0.01, eig_max=100.0)
    assert r32.Sigma.dtype == torch.float32
    torch.testing.assert_close(r32.Sigma.double(), r64.Sigma, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(r32.mu.double(), r64.mu, rtol=0, atol=1e-4)


def test_bad_arguments_raise_config_error():
    C = torch.zeros(2, 5, 5)
    with pytest.raises(ConfigError, match="tau"):
        moment_covariance(C, torch.zeros(2, 2), tau=0.0, eig_min=0.1, eig_max=1.0)
    with pytest.raises(ConfigError, match="eig_min"):
        moment_covariance(C, torch.zeros(2, 2), tau=1.0, eig_min=2.0, eig_max=1.0)
    with pytest.raises(ConfigError, match="mu"):
        moment_covariance(C, torch.zeros(3, 2), tau=1.0, eig_min=0.1, eig_max=1.0)
    with pytest.raises(ConfigError, match="response"):
        moment_covariance(torch.zeros(5, 5), torch.zeros(1, 2), tau=1.0, eig_min=0.1, eig_max=1.0)
    assert math.isfinite(float(moment_covariance(C, torch.zeros(2, 2), tau=1.0, eig_min=0.1, eig_max=1.0).sum()))


def test_masked_cells_never_win_the_argmax(rng):
    C = torch.tensor(rng.uniform(-1, 1, (3, H, W)))
    valid = torch.ones(3, H, W, dtype=torch.bool)
    valid[:, :, :6] = False
    C[0, 20, 2] = 50.0  # the global maximum lies in a masked cell
    C[1, 3, 3] = float("inf")
    C[2, 30, 1] = float("nan")
    res = covariance_from_response(C, tau=0.05, eig_min=0.01, eig_max=64.0, valid=valid)
    cropped = covariance_from_response(C[:, :, 6:], tau=0.05, eig_min=0.01, eig_max=64.0)
    torch.testing.assert_close(res.mu, cropped.mu + torch.tensor([6.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(res.peak, C[:, :, 6:].flatten(1).amax(1))
    torch.testing.assert_close(res.Sigma, cropped.Sigma)
    assert not (res.flags & int(CovFlag.UNINFORMATIVE)).any()


def test_flat_flag_with_a_border_mask_and_a_near_flat_map():
    C = torch.full((3, H, W), 0.2, dtype=torch.float64)
    C[1, 25, 30] += 1e-4  # 2e-3 tau (tau = 0.05): a real, if tiny, peak
    valid = torch.ones(3, H, W, dtype=torch.bool)
    valid[:, :15] = False  # top rows outside the image
    C[2, :15] = 3.0  # and what lies there must not matter
    res = covariance_from_response(C, tau=0.05, eig_min=0.01, eig_max=64.0, valid=valid)
    assert [bool(f & CovFlag.FLAT) for f in res.flags] == [True, False, True]


def test_far_negative_responses_float32_matches_float64(rng):
    """tau 0.01 and NCC-range maps put exp(C/tau - max) far into the float32 subnormal range; the
    logit floor must not change the result."""
    C = torch.tensor(rng.uniform(-1, 1, (20, H, W)))
    C[:, 20, 20] = 1.0
    mu = torch.tensor(rng.uniform(18, 22, (20, 2)))
    r64 = moment_covariance(C, mu, tau=0.01, return_details=True, **WIDE)
    r32 = moment_covariance(C.float(), mu.float(), tau=0.01, return_details=True, **WIDE)
    for i, (_, S, _) in enumerate(brute_force(C, mu.numpy(), 0.01)):
        np.testing.assert_allclose(r64.raw[i].numpy(), S, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(r32.raw.double(), r64.raw, rtol=1e-3, atol=1e-5)  # float32 logits: ~1e-5 tau


def test_cache_blocked_passes_equal_the_autograd_path(rng, monkeypatch):
    # more maps than one block holds (CHUNK_CELLS / 41^2 = 77), some cut by a mask, one flat, one
    # NaN outside its mask: the blocked no-grad torch evaluation must give what the one-pass autograd
    # one gives (the compiled kernel, off here, is compared with both in test_covariance_fastpath.py)
    from momentba_plugin.covariance.moments import CHUNK_CELLS

    monkeypatch.setenv("MOMENTBA_NO_FASTPATH", "1")

    n = 3 * CHUNK_CELLS // (H * W) + 5
    C = torch.from_numpy(rng.uniform(-1, 1, (n, H, W))).float()
    C[7] = 0.3
    valid = torch.ones(n, H, W, dtype=torch.bool)
    valid[::9, :, :6] = False
    C[9, :, :3] = float("nan")  # outside the mask of map 9
    mu = torch.from_numpy(rng.uniform(15, 25, (n, 2))).float()
    opts = dict(tau=0.05, eig_min=0.01, eig_max=400.0, valid=valid, return_details=True)
    blocked = moment_covariance(C, mu, **opts)
    tracked = moment_covariance(C.clone().requires_grad_(True), mu, **opts)
    assert torch.equal(blocked.flags, tracked.flags) and blocked.flags[7] & CovFlag.FLAT
    torch.testing.assert_close(blocked.Sigma, tracked.Sigma.detach(), rtol=1e-5, atol=1e-6)
    assert torch.isfinite(blocked.Sigma).all()
