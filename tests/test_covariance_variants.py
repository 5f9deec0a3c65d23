"""Covariance kinds (isotropic, constant, structure), the kind switch and the per-match statistics."""
import math

import numpy as np
import pytest
import torch

from momentba_plugin.covariance import (
    KINDS,
    CovFlag,
    covariance_from_response,
    covariance_statistics,
    entropy,
    make_covariance,
    structure_covariance,
)
from momentba_plugin.errors import ConfigError

OPTS = dict(tau=0.05, eig_min=0.01, eig_max=100.0)


@pytest.fixture
def maps():
    rng = np.random.default_rng(3)
    C = torch.tensor(rng.uniform(-1, 1, (6, 41, 41)))
    C[0] = 0.5  # flat
    return C


def test_isotropic_is_half_trace_of_anisotropic(maps):
    a = covariance_from_response(maps, kind="anisotropic", **OPTS)
    i = covariance_from_response(maps, kind="isotropic", **OPTS)
    half_trace = 0.5 * (a.Sigma[:, 0, 0] + a.Sigma[:, 1, 1])
    torch.testing.assert_close(i.Sigma, half_trace[:, None, None] * torch.eye(2, dtype=torch.float64))
    torch.testing.assert_close(i.mu, a.mu)


def test_constant_is_identity_except_uninformative(maps):
    c = covariance_from_response(maps, kind="constant", **OPTS)
    assert c.flags[0] & CovFlag.FLAT
    torch.testing.assert_close(c.Sigma[0], 100.0 * torch.eye(2, dtype=torch.float64))
    torch.testing.assert_close(c.Sigma[1:], torch.eye(2, dtype=torch.float64).expand(5, 2, 2))


def test_unknown_kind_and_option_name_the_valid_ones():
    with pytest.raises(ConfigError) as err:
        make_covariance("anisotropc")
    assert all(k in str(err.value) for k in KINDS)
    with pytest.raises(ConfigError, match="sigma_w"):
        make_covariance("isotropic", sigmaw=3.0)


def test_structure_covariance_of_a_quadratic_image_matches_closed_form():
    # I = a (x-x0)^2 + b (y-y0)^2: central differences are exact, grad = (2a dx, 2b dy)
    a, b, x0, y0, w, scale = 0.7, 0.2, 30.0, 25.0, 2, 4.0
    y, x = np.mgrid[0:60, 0:70].astype(np.float64)
    image = a * (x - x0) ** 2 + b * (y - y0) ** 2
    pts = np.array([[33.0, 21.0], [28.0, 27.0], [36.2, 24.8]])
    Sigma = structure_covariance(torch.tensor(image), torch.tensor(pts), window=2, scale=scale, eig_min=1e-9, eig_max=1e9)
    K = 2 * w + 1
    for p, S in zip(np.round(pts), Sigma.numpy()):
        dx, dy = p[0] - x0, p[1] - y0
        sx2 = K * (w * (w + 1) * (2 * w + 1) / 3 + K * dx * dx)  # sum over the window of (x - x0)^2
        sy2 = K * (w * (w + 1) * (2 * w + 1) / 3 + K * dy * dy)
        M = np.array([[4 * a * a * sx2, 4 * a * b * K * K * dx * dy], [4 * a * b * K * K * dx * dy, 4 * b * b * sy2]])
        np.testing.assert_allclose(S, scale * np.linalg.inv(M), rtol=1e-10, atol=1e-15)


def test_structure_covariance_of_an_edge_is_eig_max_along_it():
    # intensity ramp along g: the structure tensor has rank one; along the edge nothing is known
    g = np.array([3.0, 4.0])
    y, x = np.mgrid[0:40, 0:40].astype(np.float64)
    image = g[0] * x + g[1] * y
    Sigma = structure_covariance(image.astype(np.float32), torch.tensor([[20.0, 20.0]]), window=3, scale=2.0,
                                 eig_min=1e-3, eig_max=50.0)[0].double().numpy()
    lam, V = np.linalg.eigh(Sigma)
    assert lam[1] == pytest.approx(50.0, rel=1e-6)
    assert lam[0] == pytest.approx(2.0 / (49 * 25.0), rel=1e-3)  # float32; scale / (K |g|^2)
    assert abs(V[:, 0] @ g) / np.linalg.norm(g) == pytest.approx(1.0, abs=1e-6)  # tight across the edge


def test_structure_kind_on_response_maps_tightens_with_peak_sharpness():
    y, x = torch.meshgrid(torch.arange(41.0), torch.arange(41.0), indexing="ij")
    d2 = (x - 20.3) ** 2 + (y - 19.6) ** 2
    C = torch.stack([-0.01 * d2, -0.1 * d2]).double()
    s = covariance_from_response(C, kind="structure", structure_scale=1e-3, **OPTS).Sigma
    assert s[1, 0, 0] < s[0, 0, 0] and s[1, 1, 1] < s[0, 1, 1]
    assert (torch.linalg.eigvalsh(s) > 0).all()


def test_statistics_of_known_matrices():
    th = 0.4
    R = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64)
    S = torch.stack([torch.diag(torch.tensor([4.0, 1.0], dtype=torch.float64)), R @ torch.diag(torch.tensor([9.0, 3.0], dtype=torch.float64)) @ R.T])
    P = torch.zeros(2, 5, 5, dtype=torch.float64)
    P[0] = 1.0  # uniform over 25 cells
    P[1, 2, 2] = 1.0  # a delta
    st = covariance_statistics(S, P)
    torch.testing.assert_close(st["trace"], torch.tensor([5.0, 12.0], dtype=torch.float64))
    torch.testing.assert_close(st["anisotropy"], torch.tensor([4.0, 3.0], dtype=torch.float64))
    torch.testing.assert_close(st["angle"], torch.tensor([0.0, th], dtype=torch.float64))
    torch.testing.assert_close(st["entropy"], torch.tensor([math.log(25.0), 0.0], dtype=torch.float64))
    torch.testing.assert_close(entropy(P), st["entropy"])


def test_moment_entropy_of_a_flat_map_is_that_of_the_window():
    C = torch.zeros(1, 41, 41, dtype=torch.float64)
    res = covariance_from_response(C, return_entropy=True, sigma_w=1e6, **{**OPTS, "tau": 1.0})
    assert res.entropy[0].item() == pytest.approx(math.log(41 * 41), rel=1e-9)  # window ~ uniform
