"""Coefficient completion, Boundary validation, duration map, pose error."""

import pytest
import torch

from se3gym.geometry import metrics, se3
from se3gym.trajectory import Boundary, complete, duration, n_free, pose_error

F64 = torch.float64


def _poses(gen, n, dtype=F64):
    return se3.exp(torch.randn(n, 6, generator=gen, dtype=dtype))


def _boundary(gen, n, dtype=F64, scale=1.0):
    tw = lambda: torch.randn(n, 6, generator=gen, dtype=dtype) * scale
    return Boundary(_poses(gen, n, dtype), _poses(gen, n, dtype), tw(), tw(), tw(), tw())


@pytest.mark.parametrize("s", [1, 2, 3])
def test_completion_meets_boundary_data(s, gen):
    """xi^(k)(0) and xi^(k)(T), k <= s-2, to 1e-10 (float64), all degrees up to 12, T in [0.1, 10]."""
    T = torch.tensor([0.1, 0.3, 1.0, 3.0, 10.0], dtype=F64)
    b = _boundary(gen, 5)
    for n in range(2 * s - 2, 13):
        c_free = torch.randn(5, 6, n_free(n, s), generator=gen, dtype=F64) * 3
        poly = complete(c_free, b, T, s)
        assert poly.degree == n and poly.shape == (5,)
        torch.testing.assert_close(poly.normalized[..., 2 * s - 2:], c_free, rtol=0, atol=0)
        ends = torch.stack((torch.zeros_like(T), T), -1)
        for k in range(s - 1):
            got = poly.twist(ends, k)  # (5, 2, 6)
            want = torch.stack((b.derivative(k, "start"), b.derivative(k, "end")), 1)
            err = (got - want).abs().max()
            assert float(err) <= 1e-10, (s, n, k, float(err))


def test_completion_s3_matches_paper_linear_system(gen):
    """The paper's raw-time system [[1,0,..],[0,1,..],[1,T,T^2,..],[0,1,2T,..]] c = (xi0, dxi0, xiT, dxiT)."""
    b = _boundary(gen, 1)
    T = 1.7
    poly = complete(torch.randn(1, 6, 4, generator=gen, dtype=F64), b, T, 3)
    c = poly.coeffs[0]  # (6, 8), raw time, degree 7
    j = torch.arange(8, dtype=F64)
    A = torch.stack((j == 0, j == 1)).to(F64)
    A = torch.cat((A, (T ** j)[None], (j * T ** (j - 1).clamp_min(0))[None]))
    lhs = c @ A.T  # (6, 4)
    rhs = torch.stack((b.xi0[0], b.dxi0[0], b.xiT[0], b.dxiT[0]), -1)
    torch.testing.assert_close(lhs, rhs, rtol=1e-12, atol=1e-12)


def test_completion_is_differentiable_in_T_and_c_free(gen):
    b = _boundary(gen, 2)
    c = torch.randn(2, 6, 3, generator=gen, dtype=F64, requires_grad=True)
    T = torch.tensor([0.8, 2.0], dtype=F64, requires_grad=True)
    tau = torch.tensor([0.0, 0.3, 1.0], dtype=F64)

    def f(c, T):
        p = complete(c, b, T, 3)
        return p.twist(tau[None] * T[:, None]), p.coeffs

    assert torch.autograd.gradcheck(f, (c, T))
    # gradients are finite at t = 0 (the powers use a cumulative product, not pow)
    out = complete(c, b, T, 3).twist(torch.zeros(2, 1, dtype=F64), 0).sum()
    gc, gT = torch.autograd.grad(out, (c, T))
    assert bool(torch.isfinite(gc).all() and torch.isfinite(gT).all())


def test_completion_float32(gen):
    b = _boundary(gen, 3, torch.float32)
    T = torch.tensor([0.1, 1.0, 10.0])
    poly = complete(torch.randn(3, 6, 9, generator=gen), b, T, 3)
    got = poly.twist(torch.stack((torch.zeros(3), T), -1), 1)
    want = torch.stack((b.dxi0, b.dxiT), 1)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_completion_broadcasts_shared_boundary(gen):
    b = _boundary(gen, 1)[0]
    poly = complete(torch.randn(4, 6, 5, generator=gen, dtype=F64), b, 2.0, 2)
    assert poly.shape == (4,)
    torch.testing.assert_close(poly.twist(torch.zeros(1, dtype=F64)), b.xi0.expand(4, 1, 6))


@pytest.mark.parametrize("make, match", [
    (lambda b, c: complete(c, b, 1.0, 4), "s must be"),
    (lambda b, c: complete(c, b, 0.0, 3), "T must be"),
    (lambda b, c: complete(c, b, float("nan"), 3), "T"),
    (lambda b, c: complete(c[..., :0], b, 1.0, 3), "degree too low"),
    (lambda b, c: complete(torch.zeros(2, 6, 10, dtype=F64), b, 1.0, 3), "degree 13 > 12"),
    (lambda b, c: complete(torch.zeros(2, 5, 3, dtype=F64), b, 1.0, 3), r"\(\.\.\., 6, n_f\)"),
    (lambda b, c: complete(c.float(), b, 1.0, 3), "dtype"),
    (lambda b, c: complete(torch.full_like(c, float("nan")), b, 1.0, 3), "NaN"),
    (lambda b, c: complete(torch.zeros(3, 6, 2, dtype=F64), b, 1.0, 3), "broadcast"),
    (lambda b, c: complete(c, "boundary", 1.0, 3), "Boundary"),
])
def test_completion_bad_input(make, match, gen):
    b = _boundary(gen, 2)
    c = torch.randn(2, 6, 3, generator=gen, dtype=F64)
    with pytest.raises(ValueError, match=match):
        make(b, c)


def test_boundary_validation_and_helpers(gen):
    g0, gT = _poses(gen, 3), _poses(gen, 3)
    b = Boundary(g0, gT)  # rest to rest by default
    assert b.shape == (3,) and torch.equal(b.xi0, torch.zeros(6, dtype=F64))
    torch.testing.assert_close(b.relative(), se3.inverse(g0) @ gT)
    torch.testing.assert_close(g0 @ b.relative(), gT)
    assert b[1].shape == () and b[:2].shape == (2,)
    assert b.to(torch.float32).dtype == torch.float32
    bad_pose = g0.clone()
    bad_pose[0, :3, :3] *= 1.1
    nan_pose = g0.clone()
    nan_pose[1, 0, 3] = float("nan")
    cases = [
        (lambda: Boundary(bad_pose, gT), "g0"),
        (lambda: Boundary(g0, nan_pose), "gT.*NaN"),
        (lambda: Boundary(g0[..., :3, :], gT), r"g0.*\(\.\.\., 4, 4\)"),
        (lambda: Boundary(g0, gT, xi0=torch.zeros(3, 5, dtype=F64)), r"xi0.*\(\.\.\., 6\)"),
        (lambda: Boundary(g0, gT, dxiT=torch.full((3, 6), float("inf"), dtype=F64)), "dxiT.*NaN or Inf"),
        (lambda: Boundary(g0, gT, xiT=torch.zeros(3, 6)), "xiT.*dtype"),
        (lambda: Boundary(g0, gT, xi0=torch.zeros(4, 6, dtype=F64)), "broadcast"),
        (lambda: b.derivative(2, "start"), "k in"),
    ]
    for make, match in cases:
        with pytest.raises(ValueError, match=match):
            make()


def test_duration_map():
    tau = torch.tensor([-50.0, -1.0, 0.0, 1.0, 5.0, 50.0], dtype=F64, requires_grad=True)
    T = duration(tau)
    want = torch.clamp(torch.log1p(torch.exp(tau.detach().clamp(max=30))) + 0.01, max=10.0)
    want[-1] = 10.0
    torch.testing.assert_close(T.detach(), want)
    assert float(T.detach().min()) > 0.01 - 1e-12 and float(T.detach().max()) <= 10.0
    (g,) = torch.autograd.grad(T.sum(), tau)
    torch.testing.assert_close(g[:5], torch.sigmoid(tau.detach()[:5]))
    assert float(g[5]) == 0.0
    torch.testing.assert_close(duration(torch.tensor([0.0]), eps=0.1, T_max=0.5), torch.tensor([0.5]))
    for kw in ({"eps": 0.0}, {"T_max": 0.001}, {"eps": float("nan")}):
        with pytest.raises(ValueError):
            duration(torch.zeros(2), **kw)
    with pytest.raises(ValueError, match="NaN"):
        duration(torch.tensor([float("nan")]))


def test_pose_error(gen):
    W = metrics.sample("WCB", 4, gen)
    g_target = _poses(gen, 4)
    e = torch.randn(4, 6, generator=gen, dtype=F64) * 0.3
    g_hat = g_target @ se3.exp(e)
    got = pose_error(g_hat, g_target, W)
    torch.testing.assert_close(got, (e * (W @ e[..., None])[..., 0]).sum(-1), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(pose_error(g_target, g_target, W), torch.zeros(4, dtype=F64), rtol=0, atol=1e-24)
    with pytest.raises(ValueError, match="g_target"):
        pose_error(g_hat, 2 * g_target, W)
    with pytest.raises(ValueError, match="positive definite"):
        pose_error(g_hat, g_target, -W)
