"""The compiled covariance kernel (covariance/_fastpeaks.c via fastpath.py) against the torch code.

Each case runs the public functions twice: with MOMENTBA_NO_FASTPATH=1 (the torch reference) and
without (the kernel; a spy checks it really ran). Tolerances are float32's: the two paths sum the
same float32 terms in different orders, with different exp implementations. The kernel instance is
the one MOMENTBA_FASTPATH_ISA names (`make test-isa` runs this file with sse2), else the widest the
CPU runs; the last tests compare every instance the CPU runs.
"""
import numpy as np
import pytest
import torch

from momentba_plugin.covariance import CovFlag, covariance_from_response, fastpath, locate_peaks, moment_covariance
from momentba_plugin.covariance.model import make_covariance
from momentba_plugin.covariance.peak import subpixel_peak
from momentba_plugin.errors import ConfigError

pytestmark = [pytest.mark.skipif(not fastpath.built(), reason="compiled covariance kernel not built (pip install -e .)"),
              pytest.mark.numerics]

OPTS = dict(tau=0.02, sigma_w=15.0, eig_min=0.01, eig_max=400.0)
#: px^2. The atol allows for the torch reference's own float32 error: its closed-form eigenvalue clamp
#: loses about eps32 * lambda_max on the minor axis (2.7e-5 px^2 measured at lambda_max 400; the
#: kernel clamps in float64 and is checked against the float64 torch path below)
SIGMA_TOL = dict(rtol=1e-4, atol=1e-5 + 1e-7 * OPTS["eig_max"])
#: and per matrix, of its trace: an off-diagonal element is a sum that cancels, so its float32 error
#: follows the matrix's size, not its own. Measured max |dSigma| / tr(Sigma) between torch (AVX2 or
#: ATEN_CPU_CAPABILITY=default) and the kernel's AVX2 / SSE2 instances on these cases: 2.8e-6 (the
#: elementwise SIGMA_TOL alone was exceeded 1.08x by torch-default vs SSE2); 2e-5 leaves 7x
SIGMA_TRACE_RTOL = 2e-5
MU_TOL = dict(rtol=0.0, atol=1e-5)  # cells


@pytest.fixture
def kernel_calls(monkeypatch):
    """Counts the kernel calls; the fast path is enabled whatever the environment says (the SSE2
    instance on a CPU without AVX2, where it is off by default)."""
    monkeypatch.delenv(fastpath.ENV_DISABLE, raising=False)
    if not fastpath.available() and fastpath.supported_instances():
        monkeypatch.setenv(fastpath.ENV_ISA, fastpath.supported_instances()[0])
    if not fastpath.available():
        pytest.skip("the covariance kernel has no instance this CPU runs")
    calls = []
    real = fastpath.covariance

    def spy(*args, **kwargs):
        calls.append(args[2])
        return real(*args, **kwargs)

    monkeypatch.setattr(fastpath, "covariance", spy)
    return calls


def reference(monkeypatch, fn):
    """fn() on the torch path."""
    monkeypatch.setenv(fastpath.ENV_DISABLE, "1")
    try:
        return fn()
    finally:
        monkeypatch.delenv(fastpath.ENV_DISABLE)


def both(monkeypatch, kernel_calls, fn):
    """(torch result, kernel result) of fn(); asserts that the kernel ran for the second."""
    ref = reference(monkeypatch, fn)
    n = len(kernel_calls)
    got = fn()
    assert len(kernel_calls) > n, "the compiled path was not taken"
    return ref, got


def assert_same_result(ref, got):
    """CovarianceResult equality at float32 tolerance; flags and peak values identical."""
    assert torch.equal(ref.flags, got.flags), (ref.flags, got.flags)
    torch.testing.assert_close(got.peak, ref.peak, rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(got.mu, ref.mu, **MU_TOL)
    assert_sigma_close(got.Sigma, ref.Sigma)
    assert torch.isfinite(got.Sigma).all()


def assert_sigma_close(got, ref):
    """(N, 2, 2) px^2 equal within SIGMA_TOL elementwise plus SIGMA_TRACE_RTOL of each matrix's trace."""
    assert got.shape == ref.shape and torch.equal(torch.isnan(got), torch.isnan(ref))
    diff = (got.double() - ref.double()).abs().nan_to_num(0.0)
    trace = ref.double().diagonal(dim1=1, dim2=2).sum(-1).abs().nan_to_num(0.0)[:, None, None]
    tol = SIGMA_TOL["atol"] + SIGMA_TOL["rtol"] * ref.double().abs().nan_to_num(0.0) + SIGMA_TRACE_RTOL * trace
    assert (diff <= tol).all(), f"worst |dSigma| / tolerance {float((diff / tol).max()):.2f}"


def random_maps(rng, n, H=41, W=41):
    """NCC-like maps: uniform in [-1, 1] (most cells far below the peak: the logit floor is hit)."""
    return torch.from_numpy(rng.uniform(-1, 1, (n, H, W))).float()


def gaussian_maps(rng, n, H=41, W=41):
    """Smooth anisotropic peaks at off-grid positions, some near the edges, plus a little noise."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    c = rng.uniform([1, 1], [W - 2, H - 2], (n, 2))
    out = np.empty((n, H, W))
    for k in range(n):  # test data only
        ang = rng.uniform(0, np.pi)
        R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        A = R @ np.diag(rng.uniform(0.02, 0.5, 2)) @ R.T
        dx, dy = x - c[k, 0], y - c[k, 1]
        out[k] = np.exp(-(A[0, 0] * dx * dx + 2 * A[0, 1] * dx * dy + A[1, 1] * dy * dy))
    out += 0.01 * rng.standard_normal(out.shape)
    return torch.from_numpy(out).float()


@pytest.fixture
def rng():
    return np.random.default_rng(11)


@pytest.mark.parametrize("kind", ["random", "gaussian"])
@pytest.mark.parametrize("masked", [False, True])
def test_full_step_equals_torch(monkeypatch, kernel_calls, rng, kind, masked):
    C = (random_maps if kind == "random" else gaussian_maps)(rng, 300)
    valid = None
    if masked:  # image-border cuts of several widths on every third map
        valid = torch.ones(C.shape, dtype=torch.bool)
        valid[::3, :, : int(rng.integers(1, 12))] = False
        valid[1::3, -int(rng.integers(1, 12)):, :] = False
    ref, got = both(monkeypatch, kernel_calls, lambda: covariance_from_response(C, valid=valid, **OPTS))
    assert_same_result(ref, got)
    assert_sigma_close(got.moment_Sigma, ref.moment_Sigma)
    assert kernel_calls[-1] == fastpath.LOCATE | fastpath.MOMENTS  # one fused call


def test_moment_details_equal_torch(monkeypatch, kernel_calls, rng):
    # raw moments, eigenvalues and the mean offset about a given mu, off the peak and outside the map
    C = gaussian_maps(rng, 200)
    mu = torch.from_numpy(rng.uniform(-5, 45, (200, 2))).float()
    run = lambda: moment_covariance(C, mu, **OPTS, return_details=True)  # noqa: E731
    ref, got = both(monkeypatch, kernel_calls, run)
    assert torch.equal(ref.flags, got.flags)
    torch.testing.assert_close(got.mean_offset, ref.mean_offset, rtol=1e-4, atol=1e-5)
    assert kernel_calls[-1] == fastpath.MOMENTS
    exact = moment_covariance(C.double(), mu.double(), **OPTS, return_details=True)  # float64 torch
    # a window far from the peak makes raw nearly singular (trace up to ~3000 px^2): its minor
    # eigenvalue, from float32 moments, is then good to ~1e-7 of the trace only, on either path
    scale = exact.raw.diagonal(dim1=1, dim2=2).sum(1)
    for other in (ref, exact):
        for name in ("Sigma", "raw", "eigvals"):
            a, b = getattr(got, name).double(), getattr(other, name).double()
            tol = 1e-5 + 1e-4 * b.abs() + 2e-7 * scale.view(-1, *[1] * (b.ndim - 1))
            assert ((a - b).abs() <= tol).all(), (name, float(((a - b).abs() / tol).max()))


def test_special_maps_give_the_same_flags_and_values(monkeypatch, kernel_calls, rng):
    H, W = 41, 41
    C = random_maps(rng, 13)
    valid = torch.ones(C.shape, dtype=torch.bool)
    C[0, 10, 12] = float("nan")  # NaN in a valid cell -> NAN
    C[1, 5, 5] = float("inf")  # +inf -> NAN
    C[2, :, :4] = float("nan")  # NaN only in masked cells: ignored
    valid[2, :, :4] = False
    valid[3] = False  # all masked -> EMPTY
    C[4] = 0.25  # flat -> FLAT
    C[5] = 0.25 + 1e-9 * torch.rand(H, W)  # flat within FLAT_TOL * tau
    C[6, 0, 17] = 5.0  # peak on the top edge -> BORDER_PEAK
    C[7, 20, 40] = 5.0  # on the right edge
    C[8, 20, 7] = 5.0  # next to a masked column
    valid[8, :, :7] = False
    C[9] = -1.0  # far below the peak everywhere: every cell at the logit floor but one
    C[9, 20, 20] = 1.0
    C[10, 3:9, 3:9] = float("-inf")  # -inf cells: probability 0
    C[11, 12, 12] = C[11, 30, 30] = 7.0  # a tie: the first maximum wins
    C[12] = -1.0
    C[12, 10, 10], C[12, 20, 20] = -0.0, 0.0  # -0 == +0: the first of them wins
    ref, got = both(monkeypatch, kernel_calls, lambda: covariance_from_response(C, valid=valid, **OPTS))
    assert_same_result(ref, got)
    flags = got.flags
    assert flags[0] & CovFlag.NAN and flags[1] & CovFlag.NAN and not flags[2] & CovFlag.NAN
    assert flags[3] & CovFlag.EMPTY and flags[4] & CovFlag.FLAT and flags[5] & CovFlag.FLAT
    assert all(flags[k] & CovFlag.BORDER_PEAK for k in (6, 7, 8))
    assert (got.mu[11] - 12.0).abs().max() <= 0.5  # the first of the two maxima
    assert got.mu[12].tolist() == [10.0, 10.0]


def test_odd_shape_cell_size_and_threads(monkeypatch, kernel_calls, rng):
    # H != W, both odd, not multiples of the vector width; cell_size 2; enough maps for 2 threads
    torch.set_num_threads(2)
    C = gaussian_maps(rng, 301, H=17, W=29)
    valid = torch.rand(C.shape, generator=torch.Generator().manual_seed(3)) > 0.05  # scattered masked cells
    for cell in (2.0, 0.5):
        run = lambda: covariance_from_response(C, valid=valid, **OPTS, cell_size=cell)  # noqa: E731
        ref, got = both(monkeypatch, kernel_calls, run)
        assert_same_result(ref, got)


@pytest.mark.parametrize("n", [0, 1])
def test_zero_and_one_map(monkeypatch, kernel_calls, rng, n):
    C = gaussian_maps(rng, n)
    ref, got = both(monkeypatch, kernel_calls, lambda: covariance_from_response(C, **OPTS))
    assert got.mu.shape == (n, 2) and got.Sigma.shape == (n, 2, 2) and got.flags.dtype == torch.int32
    assert_same_result(ref, got)


def test_underflow_flag(monkeypatch, kernel_calls):
    # a sharp peak in one corner, the window (sigma_w 1 px) about the other: no mass left
    C = torch.full((1, 41, 41), -1.0)
    C[0, 2, 2] = 1.0
    mu = torch.tensor([[38.0, 38.0]])
    run = lambda: moment_covariance(C, mu, tau=0.01, sigma_w=1.0, eig_min=0.01, eig_max=400.0,  # noqa: E731
                                    return_details=True)
    ref, got = both(monkeypatch, kernel_calls, run)
    assert got.flags[0] & CovFlag.UNDERFLOW and torch.equal(ref.flags, got.flags)
    torch.testing.assert_close(got.Sigma, ref.Sigma)


def test_peaks_then_covariance_at(monkeypatch, kernel_calls, rng):
    # the tracker's split: peaks located once, covariances for several tau and kinds
    C = gaussian_maps(rng, 150)
    ref_peaks, peaks = both(monkeypatch, kernel_calls, lambda: locate_peaks(C))
    torch.testing.assert_close(peaks.mu, ref_peaks.mu, **MU_TOL)
    assert torch.equal(peaks.flags, ref_peaks.flags) and torch.equal(peaks.peak, ref_peaks.peak)
    for tau in (0.01, 0.1):
        for kind in ("anisotropic", "isotropic", "structure"):
            model = make_covariance(kind, tau=tau, sigma_w=10.0, eig_min=0.25, eig_max=100.0)
            ref, got = both(monkeypatch, kernel_calls, lambda: model.covariance_at(peaks))
            assert_same_result(ref, got)


def test_subpixel_peak_is_exact_on_a_sampled_quadratic(kernel_calls):
    # ground truth, not the torch path: f = -(u - 0.3)^2 - 2 (v + 0.2)^2 sampled about cell (20, 10)
    y, x = torch.meshgrid(torch.arange(31.0), torch.arange(41.0), indexing="ij")
    C = (-((x - 20.3) ** 2) - 2.0 * (y - 9.8) ** 2)[None]
    mu, peak, flags = subpixel_peak(C)
    assert kernel_calls and flags.item() == 0
    torch.testing.assert_close(mu, torch.tensor([[20.3, 9.8]]), rtol=0, atol=1e-5)


def test_gaussian_covariance_matches_the_closed_form(kernel_calls):
    # response = log N(x; m, S) and tau = 1: Sigma = (S^-1 + I / sigma_w^2)^-1 (DESIGN.md)
    S = np.array([[6.0, 1.0], [1.0, 3.0]])
    m = np.array([20.2, 19.9])  # the argmax is the cell nearest m: the offset is not clamped
    y, x = np.mgrid[0:41, 0:41].astype(np.float64)
    d = np.stack([x - m[0], y - m[1]], -1)
    C = torch.from_numpy(-0.5 * np.einsum("...i,ij,...j->...", d, np.linalg.inv(S), d))[None].float()
    sigma_w = 15.0
    res = covariance_from_response(C, tau=1.0, sigma_w=sigma_w, eig_min=1e-4, eig_max=1e4)
    assert kernel_calls and res.flags.item() == 0
    torch.testing.assert_close(res.mu[0].double(), torch.from_numpy(m), rtol=0, atol=1e-4)  # quadratic: exact fit
    expected = np.linalg.inv(np.linalg.inv(S) + np.eye(2) / sigma_w**2)
    np.testing.assert_allclose(res.Sigma[0].double().numpy(), expected, rtol=1e-4, atol=1e-5)


def test_ineligible_inputs_take_the_torch_path(kernel_calls, rng):
    C = gaussian_maps(rng, 20)
    assert fastpath.eligible(C, None)
    assert not fastpath.eligible(C.double(), None)  # float64
    assert not fastpath.eligible(C.transpose(1, 2), None)  # not contiguous
    assert not fastpath.eligible(C.clone().requires_grad_(True), None)  # autograd
    with torch.no_grad():
        assert fastpath.eligible(C.clone().requires_grad_(True), None)  # no graph is built
    n = len(kernel_calls)
    Cg = C.clone().requires_grad_(True)
    mu, _, _ = subpixel_peak(Cg)
    Sigma = moment_covariance(Cg, mu, **OPTS)
    Sigma.sum().backward()
    assert len(kernel_calls) == n and torch.isfinite(Cg.grad).all()
    covariance_from_response(C.double(), **OPTS)
    moment_covariance(C, mu.detach(), **OPTS, return_entropy=True)  # the entropy needs the torch passes
    assert len(kernel_calls) == n


def test_environment_variable_disables_it(monkeypatch, kernel_calls, rng):
    monkeypatch.setenv(fastpath.ENV_DISABLE, "1")
    assert not fastpath.available() and fastpath.built()
    covariance_from_response(gaussian_maps(rng, 5), **OPTS)
    assert not kernel_calls
    monkeypatch.setenv(fastpath.ENV_DISABLE, "0")
    assert fastpath.available()


def test_maps_wider_than_the_kernel_takes_use_torch(kernel_calls):
    C = torch.zeros(1, 1, 4096)
    C[0, 0, 100] = 1.0
    assert not fastpath.eligible(C, None)
    res = covariance_from_response(C, **OPTS)
    assert not kernel_calls and res.mu[0, 0].item() == 100.0


def _fork_child(C, queue):
    helpers_before = fastpath.pool_helpers()
    queue.put((helpers_before, float(covariance_from_response(C, **OPTS).Sigma.sum())))


@pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="no fork here")
def test_a_forked_child_starts_its_own_helper_threads(kernel_calls, rng):
    # the child inherits the pool's state but not its helper threads: without the fork handler it would
    # wait for helpers that do not exist
    import multiprocessing

    torch.set_num_threads(2)
    C = gaussian_maps(rng, 256)  # several chunks of maps: the helpers take part
    expected = float(covariance_from_response(C, **OPTS).Sigma.sum())
    assert fastpath.pool_helpers() >= 1  # the parent's helper exists now
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_fork_child, args=(C, queue))
    child.start()
    child.join(30)
    if child.exitcode is None:
        child.kill()
    assert child.exitcode == 0
    helpers_before, got = queue.get(timeout=5)
    assert helpers_before == 0 and got == pytest.approx(expected, rel=1e-6)


def tie_maps(rng, n, H, W):
    """Maps of 0 with the maximum 2 in a random set of cells of the even rows and columns: tied over
    many cells, in every lane and chunk, each isolated, so that the sub-pixel offset is exactly 0."""
    C = torch.zeros(n, H, W)
    grid = torch.from_numpy(rng.random((n, (H + 1) // 2, (W + 1) // 2)) < 0.3)
    C[:, ::2, ::2] = 2.0 * grid
    return C


@pytest.mark.parametrize("shape", [(1, 1), (3, 4), (4, 4), (5, 5), (1, 17), (8, 8), (9, 9), (41, 41), (17, 29)])
def test_first_maximum_wins_on_every_map_size(monkeypatch, kernel_calls, rng, shape):
    # sizes below, at and above one vector (16 cells) and one group (64), not multiples of either;
    # ground truth: numpy's argmax (the first maximum)
    H, W = shape
    C = tie_maps(rng, 200, H, W)
    n = H * W
    C[0] = 0.0
    C[0].view(-1)[0] = 2.0  # the max in the first cell only
    C[1] = 0.0
    C[1].view(-1)[n - 1] = 2.0  # in the last cell only (the tail of the scan)
    C[2] = 0.0  # every cell tied
    if n > 17 and W > 2:
        C[3] = 0.0
        C[3].view(-1)[[n - 17, n - 1]] = 2.0  # before and in the re-read last vector: the first of them
        C[4] = 0.0
        C[4].view(-1)[[2 * W + 2, 2]] = 2.0  # a tie in two lanes: the lower cell index wins
    ref, got = both(monkeypatch, kernel_calls, lambda: locate_peaks(C))
    first = torch.from_numpy(np.argmax(C.flatten(1).numpy(), axis=1))
    assert torch.equal(got.mu, torch.stack([first % W, first // W], 1).float())
    assert torch.equal(got.mu, ref.mu) and torch.equal(got.flags, ref.flags) and torch.equal(got.peak, ref.peak)


@pytest.mark.parametrize("shape", [(1, 1), (3, 4), (5, 5), (2, 40), (40, 2), (8, 8), (41, 41)])
def test_full_step_on_small_and_thin_maps(monkeypatch, kernel_calls, rng, shape):
    # maps narrower than a vector: the moment blocks read across rows and past the map's end
    H, W = shape
    C = (gaussian_maps if min(H, W) >= 3 else random_maps)(rng, 100, H, W)
    valid = torch.rand(C.shape, generator=torch.Generator().manual_seed(5)) > 0.1
    for mask in (None, valid):
        ref, got = both(monkeypatch, kernel_calls, lambda: covariance_from_response(C, valid=mask, **OPTS))
        assert_same_result(ref, got)


def test_masked_cells_and_infinities_in_the_scan(monkeypatch, kernel_calls, rng):
    C = random_maps(rng, 6)
    valid = torch.ones(C.shape, dtype=torch.bool)
    C[0, 3, 3], valid[0, 3, 3] = 9.0, False  # a masked cell above the max: ignored
    C[1, 2, 2], C[1, 30, 30] = float("inf"), float("-inf")  # +inf and -inf, no NaN
    C[2, 5, 5], C[2, 6, 6] = float("-inf"), float("nan")  # -inf, then a NaN: the NaN wins
    C[3, 2, 2], C[3, 21, 23] = float("inf"), float("-inf")  # cells 84 and 884, one scan lane: its sum is NaN
    C[4, 7, 7], valid[4, 7, 7] = float("nan"), False  # NaN in a masked cell only
    C[5] = float("-inf")  # every cell -inf: no peak (index 0, -inf)
    ref, got = both(monkeypatch, kernel_calls, lambda: locate_peaks(C, valid=valid))
    torch.testing.assert_close(got.mu, ref.mu, **MU_TOL)
    assert torch.equal(got.flags, ref.flags)
    torch.testing.assert_close(got.peak, ref.peak, rtol=0, atol=0, equal_nan=True)
    assert got.peak[0] < 9.0 and got.peak[1] == float("inf") and torch.isnan(got.peak[2])
    assert got.peak[3] == float("inf") and not torch.isnan(got.peak[4]) and got.peak[5] == float("-inf")


@pytest.mark.parametrize("n", [1, 31, 33, 101, 1000])
def test_thread_counts_give_identical_results(kernel_calls, rng, n):
    # chunks of maps shared by the caller and the helper threads; n not a multiple of the chunk,
    # fewer maps than threads x chunk: every map is computed by the same code, bit for bit
    C = random_maps(rng, n)
    valid = torch.ones(C.shape, dtype=torch.bool)
    valid[::7, :, :5] = False
    results = []
    for threads in (1, 2, 3, 8):
        torch.set_num_threads(threads)
        res = covariance_from_response(C, valid=valid, **OPTS)
        results.append(torch.cat([res.mu.flatten(), res.Sigma.flatten(), res.flags.float()]))
    torch.set_num_threads(2)
    for other in results[1:]:
        assert torch.equal(other, results[0])


def test_calls_from_two_threads_at_once(kernel_calls, rng):
    # one shared job at a time: a second caller runs its maps alone instead of waiting
    from concurrent.futures import ThreadPoolExecutor

    torch.set_num_threads(2)
    maps = [random_maps(rng, 500) for _ in range(4)]
    expected = [covariance_from_response(C, **OPTS).Sigma for C in maps]
    with ThreadPoolExecutor(2) as ex:
        for _ in range(5):
            got = list(ex.map(lambda C: covariance_from_response(C, **OPTS).Sigma, maps))
            assert all(torch.equal(a, b) for a, b in zip(got, expected))


def test_isa_variable_picks_each_instance_the_cpu_runs(monkeypatch, kernel_calls, rng):
    # the same maps on every instance: the same flags and peaks, float32 agreement with torch and
    # with each other (different vector widths sum in different orders)
    C = gaussian_maps(rng, 300)
    C[::7] = random_maps(rng, 300)[::7]
    ref = reference(monkeypatch, lambda: covariance_from_response(C, **OPTS))
    names = fastpath.supported_instances()
    assert "sse2" in names  # baseline x86-64
    results = {}
    for name in names:
        monkeypatch.setenv(fastpath.ENV_ISA, name.upper() if name == "sse2" else name)  # case-insensitive
        assert fastpath.instance() == name
        n = len(kernel_calls)
        results[name] = covariance_from_response(C, **OPTS)
        assert len(kernel_calls) == n + 1
        assert fastpath._library().mb_instance() == fastpath.ISA_CODES[name]  # the C side ran it
        assert_same_result(ref, results[name])
    for name in names[1:]:
        assert_same_result(results[names[0]], results[name])
    monkeypatch.setenv(fastpath.ENV_ISA, "")  # empty: the widest, but never SSE2 (torch is as fast)
    assert fastpath.instance() == (None if names == ("sse2",) else names[-1])


@pytest.mark.parametrize("value", ["avx", "sse4", "AVX-512", "1"])
def test_unknown_isa_value_is_a_config_error(monkeypatch, rng, value):
    monkeypatch.delenv(fastpath.ENV_DISABLE, raising=False)
    monkeypatch.setenv(fastpath.ENV_ISA, value)
    with pytest.raises(ConfigError, match=f"MOMENTBA_FASTPATH_ISA='{value}': expected one of sse2, avx2, avx512"):
        covariance_from_response(gaussian_maps(rng, 3), **OPTS)
    monkeypatch.setenv(fastpath.ENV_DISABLE, "1")  # the spelling is checked on the torch path too
    with pytest.raises(ConfigError, match="MOMENTBA_FASTPATH_ISA"):
        fastpath.available()


def test_an_instance_the_cpu_lacks_is_a_config_error(monkeypatch, rng):
    if not fastpath.supported_instances():
        pytest.skip("the covariance kernel was built without per-ISA instances (not GCC >= 11 on x86-64)")
    missing = [name for name in fastpath.ISA_CODES if name not in fastpath.supported_instances()]
    if not missing:
        pytest.skip("this CPU runs every kernel instance (sse2, avx2, avx512)")
    monkeypatch.delenv(fastpath.ENV_DISABLE, raising=False)
    monkeypatch.setenv(fastpath.ENV_ISA, missing[-1])
    with pytest.raises(ConfigError, match=f"MOMENTBA_FASTPATH_ISA='{missing[-1]}': this CPU does not run it"):
        covariance_from_response(gaussian_maps(rng, 3), **OPTS)
    assert fastpath._library().mb_select(fastpath.ISA_CODES[missing[-1]]) == -1  # nor does the C side take it
    monkeypatch.setenv(fastpath.ENV_DISABLE, "1")  # the torch path runs, whatever the instance asked
    assert not fastpath.available()
    assert torch.isfinite(covariance_from_response(gaussian_maps(rng, 3), **OPTS).Sigma).all()
