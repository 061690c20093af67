"""Covariant-derivative jets: oracle (geometry.levi_civita + autograd), exact solutions, symmetries."""
import math

import numpy as np
import pytest
import torch

from se3gym.geometry import Ad, curvature, levi_civita, metrics, se3
from se3gym.trajectory import Boundary, TwistPolynomial, complete, jets

F64 = torch.float64


def _poly(gen, batch=(), n=6, scale=0.6, T=1.3):
    a = torch.randn(batch + (6, n + 1), generator=gen, dtype=F64) * scale
    return TwistPolynomial.from_normalized(a, T)


@pytest.mark.parametrize("family", metrics.FAMILIES)
def test_tables_match_geometry_connection_and_curvature(family, gen):
    """The Christoffel and curvature tables reproduce geometry.levi_civita and geometry.curvature."""
    W = metrics.sample(family, 1, gen)[0]
    x, y, z = (torch.randn(5, 6, generator=gen, dtype=F64) for _ in range(3))
    m = jets.Metric(W[None])
    G = m.G[0].reshape(6, 6, 6)  # [b, a, c]
    got = torch.einsum("nb,bac,nc->na", x, G, y)
    torch.testing.assert_close(got, levi_civita(x, y, W), rtol=1e-12, atol=1e-12)
    R = jets.curvature_sum([(x[None], y[None])], z[None], m)[0]
    torch.testing.assert_close(R, curvature(x, y, z, W), rtol=1e-11, atol=1e-11)
    # per-trajectory tables equal shared ones
    mb = jets.Metric(W.expand(3, 6, 6))
    torch.testing.assert_close(mb.R, m.R.expand(3, 90, 6))


def _oracle(family, gen, k_max):
    """Y_{k+1}(t) = d/dt Y_k(t) + levi_civita(xi(t), Y_k(t)) with d/dt by nested autograd."""
    W = metrics.sample(family, 1, gen)[0]
    poly = _poly(gen, n=7)
    t = torch.linspace(0.05, 1.25, 3, dtype=F64).requires_grad_(True)
    xi = poly.twist(t)
    Y = [xi]
    for _ in range(k_max):
        dY = torch.stack([torch.autograd.grad(Y[-1][:, c].sum(), t, create_graph=True)[0] for c in range(6)], -1)
        Y.append(dY + levi_civita(xi, Y[-1], W))
    got = poly.covariant_derivatives(W, k_max, t.detach())
    for k in range(k_max + 1):
        ref = Y[k].detach()
        torch.testing.assert_close(got[k] / ref.abs().max(), ref / ref.abs().max(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("family", ["WB", "WCB"])
def test_jets_match_autograd_oracle(family, gen):
    _oracle(family, gen, 3)


@pytest.mark.slow
def test_jets_match_autograd_oracle_to_order_5(gen):  # ~45 s: nested autograd five deep
    _oracle("WCB", gen, 5)


def test_twist_derivative_orders_beyond_degree_vanish(gen):
    poly = _poly(gen, n=3)
    t = torch.linspace(0, 1.3, 4, dtype=F64)
    assert torch.equal(poly.twist(t, 4), torch.zeros(4, 6, dtype=F64))


@pytest.mark.parametrize("family", ["W0", "WH"])
def test_product_metric_translation_is_world_acceleration(family, gen):
    """For W0/WH the translational part of nabla^k V is R^T d^(k+1), with R, d from a fine
    integration and d^(k+1) from a Chebyshev fit of the integrated positions."""
    W = metrics.sample(family, 1, gen)[0]
    T = 1.2
    poly = _poly(gen, n=4, scale=0.5, T=T)
    N = 2000
    g = poly.poses(N)
    t_grid = np.linspace(0.0, T, N + 1)
    pos = g[:, :3, 3].numpy()
    cheb = [np.polynomial.chebyshev.Chebyshev.fit(t_grid, pos[:, i], 28, domain=[0, T]) for i in range(3)]
    idx = np.arange(200, N, 400)
    t = torch.as_tensor(t_grid[idx], dtype=F64)
    Y = poly.covariant_derivatives(W, 3, t)
    R = g[idx, :3, :3]
    for k in range(4):
        dk = torch.as_tensor(np.stack([c.deriv(k + 1)(t_grid[idx]) for c in cheb], -1), dtype=F64)
        ref = (R.transpose(-1, -2) @ dk[..., None])[..., 0]
        scale = ref.abs().max()
        torch.testing.assert_close(Y[k][:, 3:] / scale, ref / scale, rtol=0, atol=1e-6 * 10 ** k)


def test_product_metric_rotation_ignores_translation(gen):
    t = torch.linspace(0, 1.3, 7, dtype=F64)
    a = torch.randn(6, 8, generator=gen, dtype=F64)
    b = a.clone()
    b[3:] = torch.randn(3, 8, generator=gen, dtype=F64)
    for family in ("W0", "WH", "WC", "WB"):
        W = metrics.sample(family, 1, gen)[0]
        Ya = TwistPolynomial.from_normalized(a, 1.3).covariant_derivatives(W, 5, t)[..., :3]
        Yb = TwistPolynomial.from_normalized(b, 1.3).covariant_derivatives(W, 5, t)[..., :3]
        diff = float((Ya - Yb).abs().max() / Ya.abs().max())
        if family == "WB":  # anisotropic B couples v into omega: the control that the check can fail
            assert diff > 1e-3
        else:
            assert diff < 1e-13


def test_euclidean_quintic_is_minimum_jerk(gen):
    """W0, rest to rest, pure translation d: the quintic has E_3 = 0 and J_3 = 720 b |d|^2 / T^5;
    completion from rest with c_f = 30 d / T (degree 4) reproduces it."""
    a_w, b = 0.3, 2.5
    W = metrics.W0(a_w, b)
    d = torch.tensor([0.7, -1.2, 0.4], dtype=F64)
    T = 1.7
    c = torch.zeros(6, 1, dtype=F64)
    c[3:, 0] = 30.0 * d / T
    eye = torch.eye(4, dtype=F64)
    gT = eye.clone()
    gT[:3, 3] = d
    poly = complete(c, Boundary(eye, gT), T, s=3)
    ref = torch.zeros(6, 5, dtype=F64)
    ref[3:, 2:] = (d / T)[:, None] * torch.tensor([30.0, -60.0, 30.0], dtype=F64)
    torch.testing.assert_close(poly.normalized, ref, rtol=1e-14, atol=1e-14)
    t = torch.linspace(0, T, 11, dtype=F64)
    E = poly.el_residual(W, 3, t)
    scale = poly.covariant_derivatives(W, 4, t)[4].abs().max() / T
    assert float(E.abs().max() / scale) < 1e-12
    J = poly.energy(W, 3)
    torch.testing.assert_close(J, torch.tensor(720.0 * b * float(d @ d) / T ** 5, dtype=F64), rtol=1e-12, atol=0)
    torch.testing.assert_close(poly.end_pose(64), gT, rtol=0, atol=1e-7)  # Magnus, h^4 error
    # control: a perturbed curve is not stationary
    bent = TwistPolynomial.from_normalized(ref + 0.05 * torch.randn(6, 5, generator=gen, dtype=F64), T)
    assert float(bent.el_residual(W, 3, t).abs().max() / scale) > 1e-3


@pytest.mark.parametrize("pair", [("WH", "WC"), ("WB", "WCB")])
def test_offset_frame_transforms_by_adjoint(pair, gen):
    """WC/WCB are WH/WB seen from the offset frame h = (Q, c): with xi' = Ad_h^-1 xi,
    nabla^k V' = Ad_h^-1 nabla^k V, E_s' = Ad_h^-1 E_s and J_s' = J_s."""
    p = metrics.sample_params(1, gen)
    base, offset = pair
    if base == "WH":
        W = metrics.WH(p["H"], p["m"])[0]
        Wc = metrics.WC(p["H"], p["m"], p["Q"], p["c"])[0]
    else:
        W = metrics.WB(p["H"], p["B"])[0]
        Wc = metrics.WCB(p["H"], p["B"], p["Q"], p["c"])[0]
    h = torch.eye(4, dtype=F64)
    h[:3, :3], h[:3, 3] = p["Q"][0], p["c"][0]
    Ad_h = Ad(h)
    torch.testing.assert_close(Wc, Ad_h.T @ W @ Ad_h, rtol=1e-12, atol=1e-14)
    Ad_inv = Ad(se3.inverse(h))
    L = float(p["L"][0])
    a = torch.randn(6, 7, generator=gen, dtype=F64) * torch.tensor([1.0] * 3 + [L] * 3, dtype=F64)[:, None]
    poly = TwistPolynomial.from_normalized(a, 1.1)
    poly_c = TwistPolynomial.from_normalized(Ad_inv @ a, 1.1)
    t = torch.linspace(0, 1.1, 5, dtype=F64)
    Y, Yc = poly.covariant_derivatives(W, 5, t), poly_c.covariant_derivatives(Wc, 5, t)
    ref = Y @ Ad_inv.T
    torch.testing.assert_close(Yc / ref.abs().amax((-2, -1), keepdim=True), ref / ref.abs().amax((-2, -1), keepdim=True),
                               rtol=0, atol=1e-10)
    for s in (1, 2, 3):
        E, Ec = poly.el_residual(W, s, t) @ Ad_inv.T, poly_c.el_residual(Wc, s, t)
        torch.testing.assert_close(Ec / E.abs().max(), E / E.abs().max(), rtol=0, atol=1e-10)
        torch.testing.assert_close(poly_c.energy(Wc, s), poly.energy(W, s), rtol=1e-10, atol=0)


@pytest.mark.parametrize("family", ["W0", "WCB"])
def test_time_scaling(family, gen):
    """xi_lam(t) = lam xi(lam t): nabla^k V scales by lam^(k+1), J_s by lam^(2s-1), E_s by lam^(2s)."""
    W = metrics.sample(family, 1, gen)[0]
    poly = _poly(gen, n=5)
    lam = 1.7
    fast = TwistPolynomial.from_normalized(lam * poly.normalized, poly.T / lam)
    t = torch.linspace(0, 1.3, 6, dtype=F64)
    Y, Yf = poly.covariant_derivatives(W, 5, t), fast.covariant_derivatives(W, 5, t / lam)
    for k in range(6):
        torch.testing.assert_close(Yf[k], lam ** (k + 1) * Y[k], rtol=1e-11, atol=1e-11 * float(Yf[k].abs().max()))
    for s in (1, 2, 3):
        torch.testing.assert_close(fast.energy(W, s), lam ** (2 * s - 1) * poly.energy(W, s), rtol=1e-11, atol=0)
        E, Ef = poly.el_residual(W, s, t), fast.el_residual(W, s, t / lam)
        torch.testing.assert_close(Ef, lam ** (2 * s) * E, rtol=1e-10, atol=1e-11 * float(Ef.abs().max()))


@pytest.mark.parametrize("s", [1, 2, 3])
def test_energy_quadrature_is_exact(s, gen):
    """s n + 1 Gauss-Legendre nodes integrate |nabla^{s-1} V|^2 exactly; fewer do not."""
    W = metrics.sample("WCB", 1, gen)[0]
    n = 6
    poly = _poly(gen, n=n, scale=1.0)

    def quad(nodes_count):
        x, w = jets.gauss_legendre(nodes_count, F64)
        Y = poly.covariant_derivatives(W, s - 1, tau=x)[s - 1]
        return poly.T * (w * ((Y @ W) * Y).sum(-1)).sum()

    J = poly.energy(W, s)
    torch.testing.assert_close(J, quad(80), rtol=1e-13, atol=0)
    torch.testing.assert_close(J, quad(s * n + 1), rtol=1e-14, atol=0)
    assert float((quad(s * n // 2 + 1) - J).abs() / J) > 1e-10


def test_batched_equals_looped_and_broadcasting(gen):
    W = metrics.sample("WCB", 3, gen)
    a = torch.randn(2, 3, 6, 9, generator=gen, dtype=F64) * 0.5
    T = torch.rand(2, 3, generator=gen, dtype=F64) + 0.5
    poly = TwistPolynomial.from_normalized(a, T)
    t = torch.rand(2, 3, 5, generator=gen, dtype=F64) * T[..., None]
    E = poly.el_residual(W, 3, t)
    J = poly.energy(W, 3)
    Y = poly.covariant_derivatives(W, 4, t)
    assert E.shape == (2, 3, 5, 6) and J.shape == (2, 3) and Y.shape == (2, 3, 5, 5, 6)
    for i in range(2):
        for j in range(3):
            p = poly[i, j]
            torch.testing.assert_close(p.el_residual(W[j], 3, t[i, j]), E[i, j], rtol=1e-13, atol=1e-13)
            torch.testing.assert_close(p.energy(W[j], 3), J[i, j], rtol=1e-13, atol=0)
            torch.testing.assert_close(p.covariant_derivatives(W[j], 4, t[i, j]), Y[i, j], rtol=1e-13, atol=1e-13)
    # shared W (6, 6) and shared points (M,)
    tau = torch.linspace(0, 1, 4, dtype=F64)
    E2 = poly.el_residual(W[0], 2, tau=tau)
    E2_loop = torch.stack([torch.stack([poly[i, j].el_residual(W[0], 2, tau=tau) for j in range(3)]) for i in range(2)])
    torch.testing.assert_close(E2, E2_loop, rtol=1e-13, atol=1e-13)


def test_chunked_kernel_equals_unchunked(gen, monkeypatch):
    W = metrics.sample("WC", 40, gen)
    poly = _poly(gen, batch=(40,), n=8)
    tau = torch.linspace(0, 1, 16, dtype=F64)
    E = poly.el_residual(W, 3, tau=tau)
    monkeypatch.setattr(jets, "CHUNK_POINTS", 48)  # 3 trajectories per chunk, last chunk short
    torch.testing.assert_close(poly.el_residual(W, 3, tau=tau), E, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(poly.energy(W, 3), TwistPolynomial.energy(poly, W, 3), rtol=1e-14, atol=0)


def test_float32_agrees_with_float64(gen):
    W = metrics.sample("WCB", 8, gen)
    poly = _poly(gen, batch=(8,), n=12, scale=0.4, T=2.0)
    tau = torch.linspace(0, 1, 32, dtype=F64)
    E64 = poly.el_residual(W, 3, tau=tau)
    E32 = poly.to(torch.float32).el_residual(W.float(), 3, tau=tau.float())
    assert E32.dtype == torch.float32
    rel = (E32.double() - E64).norm(dim=-1) / E64.norm(dim=-1).amax(-1, keepdim=True)
    assert float(rel.max()) < 1e-4
    J64 = poly.energy(W, 3)
    torch.testing.assert_close(poly.to(torch.float32).energy(W.float(), 3).double(), J64, rtol=1e-4, atol=0)


def test_gradients_through_el_and_energy(gen):
    W = metrics.sample("WCB", 2, gen).requires_grad_(True)
    a = (torch.randn(2, 6, 5, generator=gen, dtype=F64) * 0.5).requires_grad_(True)
    T = torch.tensor([0.9, 1.4], dtype=F64, requires_grad=True)
    t = torch.tensor([0.1, 0.5, 0.8], dtype=F64)

    def f(a, T, W):
        p = TwistPolynomial.from_normalized(a, T)
        Ws = 0.5 * (W + W.transpose(-1, -2))  # gradcheck perturbs single entries
        return (p.el_residual(Ws, 3, t) ** 2).sum() / scale[0] + p.energy(Ws, 3).sum() / scale[1]

    with torch.no_grad():
        p = TwistPolynomial.from_normalized(a, T)
        scale = ((p.el_residual(W, 3, t) ** 2).sum(), p.energy(W, 3).sum())
    assert torch.autograd.gradcheck(f, (a, T, W), eps=1e-6, atol=1e-6, rtol=1e-5)


def _reference_recursion(X, Gt):
    """Plain out-of-place recursion Y_{k+1}^(m) = Y_k^(m+1) + sum_i C(m,i) L(xi^(i)) Y_k^(m-i), on
    raw derivatives (not Taylor-normalised), for autograd. X: (6, K+1, M, B) Taylor jet."""
    K = X.shape[1] - 1
    fact = torch.tensor([math.factorial(m) for m in range(K + 1)], dtype=X.dtype)
    D = X * fact[None, :, None, None]  # raw derivatives
    shared = Gt.shape[0] == 1

    def L_apply(x, y):  # x, y (6, M, B) -> L(x) y with L(x)[a, c] = sum_b x_b G[b, a, c]
        G = Gt.reshape(-1, 6, 6, 6)  # [B, c, a, b]
        G = G[0] if shared else G.permute(1, 2, 3, 0)  # (c, a, b[, B])
        if shared:
            return torch.einsum("cab,bmn,cmn->amn", G, x, y)
        return torch.einsum("cabn,bmn,cmn->amn", G, x, y)

    Y = [D[:, m] for m in range(K + 1)]
    vals = [Y[0]]
    for k in range(K):
        J = len(Y) - 1
        Y = [Y[m + 1] + sum(math.comb(m, i) * L_apply(D[:, i], Y[m - i]) for i in range(m + 1)) for m in range(J)]
        vals.append(Y[0])
    return torch.stack(vals, 1)


@pytest.mark.parametrize("shared", [True, False])
def test_custom_backward_matches_autograd_reference(shared, gen):
    B = 1 if shared else 3
    X = torch.randn(6, 6, 4, 3, generator=gen, dtype=F64, requires_grad=True)
    Gt = torch.randn(B, 36, 6, generator=gen, dtype=F64, requires_grad=True)
    out = jets._Recursion.apply(X, Gt)
    ref = _reference_recursion(X, Gt)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    cot = torch.randn(out.shape, generator=gen, dtype=F64)
    g = torch.autograd.grad(out, (X, Gt), cot)
    g_ref = torch.autograd.grad(ref, (X, Gt), cot)
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)
    assert torch.autograd.gradcheck(jets._Recursion.apply, (X[:, :4, :2, :].detach().requires_grad_(True), Gt))


def test_chunked_gradients_equal_unchunked(gen, monkeypatch):
    W = metrics.sample("WCB", 12, gen).requires_grad_(True)
    a = (torch.randn(12, 6, 7, generator=gen, dtype=F64) * 0.5).requires_grad_(True)
    tau = torch.linspace(0, 1, 8, dtype=F64)

    def grads():
        p = TwistPolynomial.from_normalized(a, 1.2)
        loss = (p.el_residual(W, 3, tau=tau) ** 2).sum() + p.energy(W, 2).sum()
        return torch.autograd.grad(loss, (a, W))

    ref = grads()
    monkeypatch.setattr(jets, "CHUNK_POINTS", 24)  # 3 trajectories per chunk
    for x, y in zip(grads(), ref):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)


def test_metric_cache_never_serves_stale_tables(gen):
    poly = _poly(gen, batch=(2,), n=5)
    tau = torch.linspace(0, 1, 4, dtype=F64)
    W = metrics.sample("WCB", 2, gen)
    E1 = poly.el_residual(W, 3, tau=tau)
    torch.testing.assert_close(poly.el_residual(W, 3, tau=tau), E1, rtol=0, atol=0)  # cached
    W2 = metrics.sample("WB", 2, gen)
    W.copy_(W2)  # in-place change bumps the version counter
    torch.testing.assert_close(poly.el_residual(W, 3, tau=tau), poly.el_residual(W2.clone(), 3, tau=tau))
    fresh = metrics.sample("WC", 2, gen)
    ref = poly.el_residual(fresh.clone(), 3, tau=tau)
    torch.testing.assert_close(poly.el_residual(fresh, 3, tau=tau), ref)
    assert not torch.allclose(ref, E1)
