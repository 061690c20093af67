"""Levi-Civita connection and curvature: defining properties, paper closed forms, symmetries."""
import pytest
import torch
from torch.autograd import gradcheck

from se3gym.geometry import LeviCivita, bracket, curvature, levi_civita, metrics, se3
from se3gym.geometry.lie import Ad

TOL = {torch.float32: dict(rtol=2e-4, atol=2e-4), torch.float64: dict(rtol=1e-11, atol=1e-11)}


def inner(W, a, b):
    return (a[..., None, :] @ W @ b[..., None])[..., 0, 0]


def twists(gen, k, n, dtype):
    return torch.randn(k, n, 6, generator=gen, dtype=torch.float64).to(dtype)


@pytest.mark.parametrize("family", metrics.FAMILIES)
def test_torsion_free_and_metric_compatible(family, dtype, gen):
    W = metrics.sample(family, 32, gen, dtype)
    x, y, z = twists(gen, 3, 32, dtype)
    tol = TOL[dtype]
    torch.testing.assert_close(levi_civita(x, y, W) - levi_civita(y, x, W), bracket(x, y), **tol)
    # left-invariant fields have constant <y, z>, so x<y, z> = 0 = <nabla_x y, z> + <y, nabla_x z>
    lhs = inner(W, levi_civita(x, y, W), z) + inner(W, y, levi_civita(x, z, W))
    scale = inner(W, x, x) * inner(W, y, y).sqrt() * inner(W, z, z).sqrt()
    assert float((lhs.abs() / scale).max()) < (1e-4 if dtype == torch.float32 else 1e-12)


@pytest.mark.parametrize("family", metrics.FAMILIES)
def test_koszul_formula(family, gen):
    """2 <nabla_x y, z> = <[x,y], z> - <[y,z], x> + <[z,x], y> for left-invariant fields."""
    W = metrics.sample(family, 32, gen)
    x, y, z = twists(gen, 3, 32, torch.float64)
    lhs = 2 * inner(W, levi_civita(x, y, W), z)
    rhs = inner(W, bracket(x, y), z) - inner(W, bracket(y, z), x) + inner(W, bracket(z, x), y)
    torch.testing.assert_close(lhs, rhs, **TOL[torch.float64])


def test_w0_and_wh_closed_forms(gen):
    x, y = twists(gen, 2, 32, torch.float64)
    wx, wy, vy = x[:, :3], y[:, :3], y[:, 3:]
    cross = torch.linalg.cross
    a, b = 0.3, 2.0
    W0 = metrics.W0(a, b)
    torch.testing.assert_close(levi_civita(x, y, W0), torch.cat((0.5 * cross(wx, wy), cross(wx, vy)), -1))
    p = metrics.sample_params(32, gen)
    H, m = p["H"], p["m"]
    WH = metrics.WH(H, m)
    rot = 0.5 * (cross(wx, wy) + cross(wx, H * wy) / H + cross(wy, H * wx) / H)
    torch.testing.assert_close(levi_civita(x, y, WH), torch.cat((rot, cross(wx, vy)), -1))
    # covariant acceleration A = xi_dot + nabla_xi xi = (w_dot + H^-1 (w x H w), v_dot + w x v)
    xi, xi_dot = x, y
    A = xi_dot + levi_civita(xi, xi, WH)
    w, v = xi[:, :3], xi[:, 3:]
    torch.testing.assert_close(A, torch.cat((xi_dot[:, :3] + cross(w, H * w) / H, xi_dot[:, 3:] + cross(w, v)), -1))


def paper_phi_psi(W, x, y):
    """The paper's general Phi, Psi (Levi-Civita section) for W = [[G, D^T], [D, B]]."""
    G, Dt, D, B = W[..., :3, :3], W[..., :3, 3:], W[..., 3:, :3], W[..., 3:, 3:]
    mv = lambda M, u: (M @ u[..., None])[..., 0]  # noqa: E731
    cross = torch.linalg.cross
    wx, vx, wy, vy = x[..., :3], x[..., 3:], y[..., :3], y[..., 3:]
    phi = (cross(wy, mv(G, wx) + mv(Dt, vx)) + cross(vy, mv(D, wx) + mv(B, vx))
           + cross(wx, mv(G, wy) + mv(Dt, vy)) + cross(vx, mv(D, wy) + mv(B, vy)))
    psi = cross(wy, mv(D, wx) + mv(B, vx)) + cross(wx, mv(D, wy) + mv(B, vy))
    return torch.cat((phi, psi), -1)


def paper_wc_phi_psi(J, m, CQ, x, y):
    """The paper's Phi, Psi specialised to W_C = [[J, -m C_Q], [m C_Q, m I]]."""
    cross = torch.linalg.cross
    mv = lambda M, u: (M @ u[..., None])[..., 0]  # noqa: E731
    wx, vx, wy, vy = x[..., :3], x[..., 3:], y[..., :3], y[..., 3:]
    mm = m[..., None]
    phi = (cross(wy, mv(J, wx)) + cross(wx, mv(J, wy)) - mm * cross(wy, mv(CQ, vx)) + mm * cross(vy, mv(CQ, wx))
           - mm * cross(wx, mv(CQ, vy)) + mm * cross(vx, mv(CQ, wy)))
    psi = mm * cross(wy, mv(CQ, wx)) + mm * cross(wx, mv(CQ, wy)) + mm * (cross(wy, vx) + cross(wx, vy))
    return torch.cat((phi, psi), -1)


@pytest.mark.parametrize("family", metrics.FAMILIES)
def test_paper_general_formula(family, gen):
    """nabla_x y = 1/2 [x, y] + 1/2 W^-1 (Phi, Psi) for constant-coefficient fields."""
    W = metrics.sample(family, 32, gen)
    x, y = twists(gen, 2, 32, torch.float64)
    ref = 0.5 * bracket(x, y) + 0.5 * torch.linalg.solve(W, paper_phi_psi(W, x, y))
    torch.testing.assert_close(levi_civita(x, y, W), ref, **TOL[torch.float64])


def test_paper_wc_formula(gen):
    p = metrics.sample_params(32, gen)
    L, m = p["L"], torch.rand(32, generator=gen, dtype=torch.float64) + 0.5
    # body-scale inertia so that W is well conditioned and rounding stays below the tolerance
    W = metrics.WC(p["H"] / (p["m"] * L * L)[:, None] * m[:, None], m, p["Q"], p["c"] / L[:, None])
    J, CQ = W[:, :3, :3], W[:, 3:, :3] / m[:, None, None]
    x, y = twists(gen, 2, 32, torch.float64)
    ref = 0.5 * bracket(x, y) + 0.5 * torch.linalg.solve(W, paper_wc_phi_psi(J, m, CQ, x, y))
    torch.testing.assert_close(levi_civita(x, y, W), ref, **TOL[torch.float64])


@pytest.mark.parametrize("family", metrics.FAMILIES)
def test_curvature_symmetries(family, dtype, gen):
    W = metrics.sample(family, 16, gen, dtype)
    x, y, z, w = twists(gen, 4, 16, dtype)
    R = lambda a, b, c: curvature(a, b, c, W)  # noqa: E731
    # float32 rounding of the W^-1 solves grows with the condition number (up to ~1e3 here): the
    # tolerance does too (a fixed 1e-4 failed at 1.3e-4 on another CPU's float32 kernels)
    cond = metrics.condition_number(W.double()).to(dtype)
    rtol = torch.clamp(1e-6 * cond, min=1e-4) if dtype == torch.float32 else torch.full((16,), 1e-12, dtype=dtype)

    def small(a, b, *scale):  # |a - b| relative to the per-sample size of the terms
        s = torch.stack([t.abs().reshape(16, -1).amax(-1) for t in scale]).amax(0)
        assert bool(((a - b).abs().reshape(16, -1).amax(-1) / s < rtol).all())

    Rxyz, Ryzx, Rzxy = R(x, y, z), R(y, z, x), R(z, x, y)
    small(Rxyz, -R(y, x, z), Rxyz)
    small(Rxyz + Ryzx + Rzxy, 0.0, Rxyz, Ryzx, Rzxy)  # first Bianchi identity
    n = lambda a: inner(W, a, a).sqrt()  # noqa: E731
    sc = (n(x) * n(y) * n(z) * n(w))[:, None] * torch.ones(1, dtype=dtype)
    small(inner(W, Rxyz, w)[:, None], -inner(W, R(x, y, w), z)[:, None], inner(W, Rxyz, w)[:, None], sc)
    small(inner(W, Rxyz, w)[:, None], inner(W, R(z, w, x), y)[:, None], inner(W, Rxyz, w)[:, None], sc)
    assert float(Rxyz.abs().max()) > 1e-3  # not flat


def test_w0_curvature_closed_form(gen):
    """W0 is the product SO(3)(bi-invariant) x R^3: R(x,y)z = (-1/4 (w_x x w_y) x w_z, 0)."""
    W = metrics.W0(0.7, 1.3)
    x, y, z = twists(gen, 3, 32, torch.float64)
    cross = torch.linalg.cross
    rot = -0.25 * cross(cross(x[:, :3], y[:, :3]), z[:, :3])
    torch.testing.assert_close(curvature(x, y, z, W), torch.cat((rot, torch.zeros_like(rot)), -1))


@pytest.mark.parametrize("family", ["WH", "WB"])
def test_offset_frame_equivariance(family, gen):
    """With W' = Ad_h^T W Ad_h, nabla' and R' are nabla and R conjugated by Ad_h."""
    W = metrics.sample(family, 16, gen)
    h = se3.exp(torch.randn(16, 6, generator=gen, dtype=torch.float64))
    A = Ad(h)
    Ainv = torch.linalg.inv(A)
    Wp = metrics.pullback(W, h)
    x, y, z = twists(gen, 3, 16, torch.float64)
    mv = lambda M, u: (M @ u[..., None])[..., 0]  # noqa: E731
    torch.testing.assert_close(levi_civita(x, y, Wp), mv(Ainv, levi_civita(mv(A, x), mv(A, y), W)))
    torch.testing.assert_close(curvature(x, y, z, Wp),
                               mv(Ainv, curvature(mv(A, x), mv(A, y), mv(A, z), W)), **TOL[torch.float64])


def test_fast_path_batching(gen):
    W = metrics.sample("WCB", 1, gen)[0]
    x, y, z = twists(gen, 3, 500, torch.float64)
    conn = LeviCivita(W)
    torch.testing.assert_close(conn(x, y), levi_civita(x, y, W.expand(500, 6, 6)))
    torch.testing.assert_close(levi_civita(x, y, W, Winv=torch.linalg.inv(W)), conn(x, y))
    looped = torch.stack([levi_civita(a, b, W) for a, b in zip(x[:7], y[:7])])
    torch.testing.assert_close(conn(x[:7], y[:7]), looped)
    torch.testing.assert_close(conn.curvature(x, y, z), curvature(x, y, z, W))
    Wb = metrics.sample("WC", 6, gen).reshape(2, 3, 6, 6)
    xb, yb = twists(gen, 2, 6, torch.float64)
    out = levi_civita(xb.reshape(2, 3, 6), yb.reshape(2, 3, 6), Wb)
    assert out.shape == (2, 3, 6)
    torch.testing.assert_close(out.reshape(6, 6), torch.stack([levi_civita(a, b, w) for a, b, w in zip(xb, yb, Wb.reshape(6, 6, 6))]))


def test_gradcheck_connection(gen):
    W = metrics.sample("WCB", 2, gen).requires_grad_(True)
    x, y = twists(gen, 2, 2, torch.float64)
    assert gradcheck(lambda a, b, M: levi_civita(a, b, 0.5 * (M + M.transpose(-1, -2))),
                     (x.requires_grad_(True), y.requires_grad_(True), W))


def test_bad_input():
    W = metrics.W0(1.0, 1.0)
    x = torch.ones(6, dtype=torch.float64)
    with pytest.raises(ValueError, match="NaN"):
        levi_civita(x * float("nan"), x, W)
    with pytest.raises(ValueError, match=r"y must have shape \(\.\.\., 6\)"):
        levi_civita(x, x[:5], W)
    Wn = W.clone()
    Wn[0, 3] = 0.5
    with pytest.raises(ValueError, match="not symmetric"):
        curvature(x, x, x, Wn)
    with pytest.raises(ValueError, match="not positive definite"):
        levi_civita(x, x, -W)
    with pytest.raises(ValueError, match="z must"):
        curvature(x, x, x[:3], W)
    with pytest.raises(ValueError, match="dtype"):
        levi_civita(x.float(), x, W)
