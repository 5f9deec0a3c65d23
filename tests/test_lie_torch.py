"""torch SO(3)/SE(3): agreement with the numpy module, gradcheck, finite gradients at 0 and near pi."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.autograd import gradcheck
from torch.autograd.functional import jacobian

from momentba_plugin.errors import GeometryError
from momentba_plugin.geometry import lie
from momentba_plugin.geometry import lie_torch as lt

F64 = torch.float64


def rotvecs(rng, n):
    """Rotation vectors covering 0, tiny, the series switch (0.1 rad), generic and near-pi angles."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-9, 1e-6, 0.0999999, 0.1000001, 0.4999, 0.5001, np.pi - 1e-6,
                              np.pi - 1e-9], rng.uniform(0, np.pi, n - 10)])
    return axes * angles[:, None]


def twists(rng, n):
    return np.concatenate([rng.normal(size=(n, 3)) * 2, rotvecs(rng, n)], 1)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_agrees_with_numpy(rng, dtype, tol):
    w = rotvecs(rng, 40)
    xi = twists(rng, 40)
    T = lie.se3_exp(xi)
    P = rng.normal(size=(40, 5, 3))
    t = lambda a: torch.tensor(a, dtype=dtype)
    cases = [
        (lt.hat(t(w)), lie.hat(w)),
        (lt.vee(t(lie.hat(w))), w),
        (lt.so3_exp(t(w)), lie.so3_exp(w)),
        (lt.so3_left_jacobian(t(w)), lie.so3_left_jacobian(w)),
        (lt.so3_left_jacobian_inv(t(w)), lie.so3_left_jacobian_inv(w)),
        (lt.se3_exp(t(xi)), T),
        (lt.se3_inverse(t(T)), lie.se3_inverse(T)),
        (lt.se3_compose(t(T), t(T[::-1].copy())), lie.se3_compose(T, T[::-1])),
        (lt.se3_adjoint(t(T)), lie.se3_adjoint(T)),
        (lt.transform_points(t(T), t(P)), lie.transform_points(T, P)),
        (lt.transform_points(t(T[0]), t(P[0])), lie.transform_points(T[0], P[0])),
    ]
    for got, want in cases:
        assert got.dtype == dtype
        np.testing.assert_allclose(got.double().numpy(), want, atol=tol * 10, rtol=tol)
    # logs: compare the maps they produce (at pi - 1e-9 float32 cannot tell the axis sign apart)
    R = lie.so3_exp(w)
    np.testing.assert_allclose(lie.so3_exp(lt.so3_log(t(R)).double().numpy()), R, atol=tol * 10)
    np.testing.assert_allclose(lie.se3_exp(lt.se3_log(t(T)).double().numpy()), T, atol=tol * 100)
    if dtype == torch.float64:
        np.testing.assert_allclose(lt.so3_log(t(R)).numpy(), lie.so3_log(R), atol=1e-12)
        np.testing.assert_allclose(lt.se3_log(t(T)).numpy(), lie.se3_log(T), atol=1e-10)


def test_batched_leading_dims(rng):
    xi = torch.tensor(twists(rng, 12).reshape(3, 4, 6))
    T = lt.se3_exp(xi)
    assert T.shape == (3, 4, 4, 4)
    torch.testing.assert_close(lt.se3_log(T), xi, atol=1e-9, rtol=0)


# gradcheck points: random, exactly zero, |w| = 1e-9, around the 0.1 rad switch, near pi
_W_POINTS = [np.array([0.3, -1.2, 0.7]), np.zeros(3), np.array([1.0, -2.0, 2.0]) / 3 * 1e-9,
             np.array([0.06, 0.0, -0.08]), np.array([0.0, np.pi - 1e-3, 0.0])]


@pytest.mark.parametrize("w0", _W_POINTS, ids=["random", "zero", "1e-9", "switch", "near_pi"])
@pytest.mark.parametrize("fn", [
    lt.hat, lt.so3_exp, lt.so3_left_jacobian, lt.so3_left_jacobian_inv,
    lambda w: lt.so3_log(lt.so3_exp(w)),
    lambda w: lt.se3_exp(torch.cat([w * 2.0 + 0.1, w])),
    lambda w: lt.se3_log(lt.se3_exp(torch.cat([w.flip(0), w]))),
    lambda w: lt.se3_adjoint(lt.se3_exp(torch.cat([w + 1.0, w]))),
    lambda w: lt.se3_inverse(lt.se3_exp(torch.cat([w - 0.5, w]))),
    lambda w: lt.transform_points(lt.se3_exp(torch.cat([w, w])), torch.outer(w + 1.0, w - 2.0)),
], ids=["hat", "so3_exp", "jl", "jl_inv", "so3_log_exp", "se3_exp", "se3_log_exp", "adjoint", "inverse", "transform"])
def test_gradcheck(fn, w0):
    w = torch.tensor(w0, dtype=F64, requires_grad=True)
    assert gradcheck(fn, (w,), eps=1e-7, atol=1e-6)


def test_gradcheck_so3_log_and_compose_at_random_matrices(rng):
    R = torch.tensor(Rotation.random(4, random_state=rng).as_matrix(), requires_grad=True)
    assert gradcheck(lt.so3_log, (R,), eps=1e-7, atol=1e-6)
    A = lt.se3_exp(torch.tensor(rng.normal(size=(3, 6)))).detach().requires_grad_()
    B = lt.se3_exp(torch.tensor(rng.normal(size=(3, 6)))).detach().requires_grad_()
    assert gradcheck(lt.se3_compose, (A, B), eps=1e-7, atol=1e-6)
    assert gradcheck(lt.se3_log, (A,), eps=1e-7, atol=1e-6)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.1, 2.0, np.pi - 1e-6])
def test_log_exp_jacobian_is_identity_and_exp_jacobian_at_zero(angle):
    # d/dw log(exp(w)) = I for |w| < pi: closed-form value of the gradient, including at 0 and near pi
    w = torch.tensor([2.0, -1.0, 2.0], dtype=F64) / 3 * angle
    J = jacobian(lambda v: lt.so3_log(lt.so3_exp(v)), w)
    assert torch.isfinite(J).all()
    torch.testing.assert_close(J, torch.eye(3, dtype=F64), atol=1e-6 if angle > 3 else 1e-10, rtol=0)
    if angle == 0.0:  # d exp(w)/dw_i at 0 = hat(e_i)
        Jexp = jacobian(lt.so3_exp, w)
        for i in range(3):
            torch.testing.assert_close(Jexp[..., i], lt.hat(torch.eye(3, dtype=F64)[i]))


def test_log_gradient_at_identity_equals_skew_extraction():
    # log(I + E) = vee(E) + O(E²), so at R = I the gradient of log is that of vee
    R = torch.eye(3, dtype=F64, requires_grad=True)
    J = jacobian(lt.so3_log, R)
    assert torch.isfinite(J).all()
    torch.testing.assert_close(J, jacobian(lt.vee, R))


def test_float32_gradients_finite_at_zero_and_near_pi():
    for w0 in ([0.0, 0.0, 0.0], [0.0, 0.0, np.pi - 1e-3]):
        w = torch.tensor(w0, dtype=torch.float32, requires_grad=True)
        (lt.se3_log(lt.se3_exp(torch.cat([w, w]))).sum() + lt.so3_left_jacobian_inv(w).sum()).backward()
        assert torch.isfinite(w.grad).all()


def test_bad_inputs_raise_geometry_error():
    with pytest.raises(GeometryError, match="shape"):
        lt.so3_exp(torch.zeros(4))
    with pytest.raises(GeometryError, match="torch tensor"):
        lt.se3_exp(np.zeros(6))
    with pytest.raises(GeometryError, match="floating"):
        lt.hat(torch.zeros(3, dtype=torch.int64))
