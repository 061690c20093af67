"""TwistPolynomial: exact derivatives, raw vs normalised time, batching, input validation."""
import math

import pytest
import torch

from se3gym.geometry import metrics
from se3gym.trajectory import TwistPolynomial

F64 = torch.float64


def test_twist_derivatives_match_autograd_and_raw_monomials(gen):
    c = torch.randn(6, 9, generator=gen, dtype=F64)
    T = 2.3
    poly = TwistPolynomial(c, T)
    t = torch.linspace(0.05, T, 7, dtype=F64).requires_grad_(True)  # t**0 has a NaN gradient at 0
    # reference: raw monomials sum_j c_j t^j, derivatives by autograd
    ref = [(c[None] * t[:, None, None] ** torch.arange(9, dtype=F64)).sum(-1)]
    for _ in range(5):
        ref.append(torch.stack([torch.autograd.grad(ref[-1][:, i].sum(), t, create_graph=True)[0] for i in range(6)], -1))
    for k in range(6):
        got = poly.twist(t.detach(), k)
        torch.testing.assert_close(got, ref[k].detach(), rtol=1e-10, atol=1e-10 * float(ref[k].detach().abs().max()))


def test_twist_derivative_matches_finite_difference(gen, dtype):
    poly = TwistPolynomial.from_normalized(torch.randn(3, 6, 7, generator=gen, dtype=dtype), torch.tensor([0.5, 1.0, 4.0], dtype=dtype))
    t = torch.tensor([0.1, 0.2, 0.3], dtype=dtype)
    h = 1e-3 if dtype == torch.float32 else 1e-5
    for k in range(3):
        fd = (poly.twist(t + h, k) - poly.twist(t - h, k)) / (2 * h)
        exact = poly.twist(t, k + 1)
        tol = 5e-2 if dtype == torch.float32 else 1e-6
        torch.testing.assert_close(fd, exact, rtol=tol, atol=tol * float(exact.abs().max()))


def test_normalized_and_raw_constructors_agree(gen):
    a = torch.randn(4, 6, 13, generator=gen, dtype=F64)
    T = torch.tensor([0.1, 1.0, 3.0, 10.0], dtype=F64)
    p_norm = TwistPolynomial.from_normalized(a, T)
    p_raw = TwistPolynomial(p_norm.coeffs, T)
    torch.testing.assert_close(p_raw.normalized, a, rtol=1e-13, atol=1e-13)
    tau = torch.linspace(0, 1, 9, dtype=F64)
    for k in range(4):
        torch.testing.assert_close(p_raw.twist(tau=tau, order=k), p_norm.twist(tau=tau, order=k), rtol=1e-12, atol=0)
    # coeffs multiply t**j in seconds
    t = 0.7 * T
    direct = (p_norm.coeffs * t[:, None, None] ** torch.arange(13, dtype=F64)).sum(-1)
    torch.testing.assert_close(p_norm.twist(t[:, None])[:, 0], direct, rtol=1e-11, atol=1e-11)
    # t in seconds vs tau
    torch.testing.assert_close(p_norm.twist(tau[None] * T[:, None]), p_norm.twist(tau=tau), rtol=1e-13, atol=1e-13)


def test_batching_conveniences(gen):
    a = torch.randn(2, 3, 6, 5, generator=gen, dtype=F64)
    poly = TwistPolynomial.from_normalized(a, 2.0)
    assert poly.shape == (2, 3) and poly.degree == 4 and poly.dtype == F64 and len(poly) == 2
    assert poly.T.shape == (2, 3)
    sub = poly[1, :2]
    assert sub.shape == (2,)
    torch.testing.assert_close(sub.normalized, a[1, :2])
    assert poly.reshape(6).shape == (6,)
    both = TwistPolynomial.cat([poly[0], poly[1]])
    assert both.shape == (6,)
    assert poly.to(torch.float32).dtype == torch.float32
    req = TwistPolynomial.from_normalized(a.clone().requires_grad_(True), 2.0)
    assert not req.detach().normalized.requires_grad
    tau = torch.linspace(0, 1, 4, dtype=F64)
    assert poly.twist(tau=tau).shape == (2, 3, 4, 6)
    assert poly[0, 0].twist(tau=tau).shape == (4, 6)
    assert "degree=4" in repr(poly)


@pytest.mark.parametrize("make, match", [
    (lambda: TwistPolynomial(torch.zeros(6, 4), 0.0), "T must be"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), -1.0), "T must be"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), float("nan")), "T"),
    (lambda: TwistPolynomial(torch.full((6, 4), float("nan")), 1.0), "NaN"),
    (lambda: TwistPolynomial(torch.zeros(5, 4), 1.0), r"\(\.\.\., 6, n\+1\)"),
    (lambda: TwistPolynomial(torch.zeros(6, 14), 1.0), "degree"),
    (lambda: TwistPolynomial(torch.zeros(6, 4, dtype=torch.int64), 1.0), "float32 or float64"),
    (lambda: TwistPolynomial(torch.zeros(3, 6, 4), torch.ones(2)), "broadcast"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), torch.ones((), dtype=F64)), "dtype"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).twist(torch.zeros(3), order=-1), "order"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).twist(), "exactly one"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).twist(torch.zeros(3, dtype=F64)), "dtype"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).el_residual(torch.eye(6), 4, torch.zeros(3)), "s must be"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).energy(-torch.eye(6), 2), "positive definite"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).energy(torch.eye(6, dtype=F64), 2), "dtype"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).covariant_derivatives(torch.eye(6), 6, torch.zeros(3)), "k_max"),
    (lambda: TwistPolynomial(torch.zeros(2, 6, 4), 1.0).energy(torch.eye(6).expand(3, 6, 6), 2), "broadcast"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).poses(0), "n_steps"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).poses(4, method="rk4"), "method"),
    (lambda: TwistPolynomial(torch.zeros(6, 4), 1.0).poses(4, g0=2 * torch.eye(4)), "g0"),
])
def test_bad_input_raises(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_float32_and_float64_keep_dtype(gen, dtype):
    W = metrics.sample("WC", 2, gen, dtype=dtype)
    poly = TwistPolynomial.from_normalized(torch.randn(2, 6, 8, generator=gen, dtype=dtype), torch.tensor([1.0, 2.0], dtype=dtype))
    tau = torch.linspace(0, 1, 5, dtype=dtype)
    outs = [poly.twist(tau=tau, order=2), poly.el_residual(W, 3, tau=tau), poly.energy(W, 2),
            poly.covariant_derivatives(W, 3, tau=tau), poly.poses(8), poly.end_pose(8, "euler")]
    for o in outs:
        assert o.dtype == dtype and bool(torch.isfinite(o).all())
    assert math.isclose(float(poly.T[1]), 2.0)


def test_shared_metric_over_many_chunks_matches_per_trajectory():
    """Regression: with one (6, 6) W shared by a batch larger than a kernel chunk, every chunk is
    evaluated (not only the first)."""
    import torch

    from se3gym.geometry import metrics
    from se3gym.trajectory import TwistPolynomial, jets

    gen = torch.Generator().manual_seed(7)
    B, M = 3 * jets.CHUNK_POINTS // 16 + 5, 16  # several chunks of trajectories x points
    poly = TwistPolynomial.from_normalized(0.3 * torch.randn(B, 6, 7, generator=gen, dtype=torch.float64), 1.5)
    W = metrics.sample("WCB", 1, generator=gen)[0]
    t = torch.linspace(0.0, 1.5, M, dtype=torch.float64)
    E = poly.el_residual(W, 3, t)
    assert E.shape == (B, M, 6)
    last = poly[B - 3:]
    torch.testing.assert_close(E[B - 3:], last.el_residual(W, 3, t), rtol=1e-10, atol=1e-10)
