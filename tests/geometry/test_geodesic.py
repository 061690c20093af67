"""Geodesics: closed form for W0, conservation laws, an independent ODE oracle, convergence order."""
import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from se3gym.geometry import LeviCivita, geodesic, geodesic_path, metrics, se3, so3
from se3gym.geometry.lie import Ad


def pose_error(g, h):
    return se3.log(se3.inverse(h) @ g, check=False).norm(dim=-1)


def test_w0_closed_form(dtype, gen):
    """W0: omega constant, v_body = exp(-t hat w) v0, so R = exp(t hat w) and d = t v0 (straight line)."""
    W = metrics.W0(torch.tensor(0.4, dtype=dtype), torch.tensor(2.5, dtype=dtype))
    xi0 = torch.randn(8, 6, generator=gen, dtype=torch.float64).to(dtype)
    T = 1.3
    # RKMK4 truncation error ~1.5e-7 at 64 steps (below float32 rounding), /8^4 at 512
    g, xi = geodesic(W, xi0, T, steps=64 if dtype == torch.float32 else 512)
    w, v = xi0[:, :3], xi0[:, 3:]
    R = so3.exp(T * w)
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(g[:, :3, :3], R, **tol)
    torch.testing.assert_close(g[:, :3, 3], T * v, **tol)
    torch.testing.assert_close(xi[:, :3], w, **tol)
    torch.testing.assert_close(xi[:, 3:], (R.transpose(-1, -2) @ v[..., None])[..., 0], **tol)


@pytest.mark.parametrize("family", metrics.FAMILIES)
def test_energy_and_momentum_conserved(family, gen):
    """<xi, W xi> and the spatial momentum Ad_{g^-1}^T W xi are constant along a geodesic."""
    W = metrics.sample(family, 6, gen)
    xi0 = torch.randn(6, 6, generator=gen, dtype=torch.float64)
    g, xi = geodesic_path(W, xi0, 1.0, steps=256)
    assert g.shape == (6, 257, 4, 4) and xi.shape == (6, 257, 6)
    Wx = (W[:, None] @ xi[..., None])[..., 0]
    energy = (xi * Wx).sum(-1)
    torch.testing.assert_close(energy, energy[:, :1].expand_as(energy), rtol=1e-7, atol=0)
    mu = (Ad(se3.inverse(g)).transpose(-1, -2) @ Wx[..., None])[..., 0]
    torch.testing.assert_close(mu, mu[:, :1].expand_as(mu), rtol=1e-6, atol=1e-6 * float(mu.abs().max()))
    assert bool(se3.is_pose(g).all())


def scipy_geodesic(W, xi0, T):
    """Independent oracle: DOP853 on the flattened (R, d, xi) system."""
    Wn = W.numpy()
    Winv = np.linalg.inv(Wn)

    def hatn(w):
        return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])

    def rhs(_, y):
        R, xi = y[:9].reshape(3, 3), y[12:]
        w, v = xi[:3], xi[3:]
        mu = Wn @ xi
        adT = np.concatenate((np.cross(mu[:3], w) + np.cross(mu[3:], v), np.cross(mu[3:], w)))
        return np.concatenate(((R @ hatn(w)).ravel(), R @ v, Winv @ adT))

    y0 = np.concatenate((np.eye(3).ravel(), np.zeros(3), xi0.numpy()))
    sol = solve_ivp(rhs, (0.0, T), y0, method="DOP853", rtol=1e-12, atol=1e-12)
    y = sol.y[:, -1]
    g = np.eye(4)
    g[:3, :3], g[:3, 3] = y[:9].reshape(3, 3), y[9:12]
    return torch.from_numpy(g), torch.from_numpy(y[12:])


@pytest.mark.parametrize("family", ["WH", "WCB"])
def test_matches_scipy_oracle(family, gen):
    W = metrics.sample(family, 3, gen)
    xi0 = torch.randn(3, 6, generator=gen, dtype=torch.float64)
    g, xi = geodesic(W, xi0, 0.8, steps=1000)
    for k in range(3):
        g_ref, xi_ref = scipy_geodesic(W[k], xi0[k], 0.8)
        torch.testing.assert_close(g[k], g_ref, rtol=0, atol=1e-8)
        torch.testing.assert_close(xi[k], xi_ref, rtol=0, atol=1e-8)


def test_fourth_order_convergence(gen):
    W = metrics.sample("WCB", 4, gen)
    xi0 = torch.randn(4, 6, generator=gen, dtype=torch.float64)
    g_ref, xi_ref = geodesic(W, xi0, 1.0, steps=2048)
    errs = []
    for n in (64, 128, 256):
        g, xi = geodesic(W, xi0, 1.0, steps=n)
        errs.append(float((pose_error(g, g_ref) + (xi - xi_ref).norm(dim=-1)).max()))
    ratios = [errs[i] / errs[i + 1] for i in range(2)]
    assert all(13.0 < r < 19.0 for r in ratios), (errs, ratios)


def test_float32_and_batching(gen):
    W = metrics.sample("WC", 5, gen)
    xi0 = torch.randn(5, 6, generator=gen, dtype=torch.float64)
    T = torch.rand(5, generator=gen, dtype=torch.float64) + 0.2
    g64, xi64 = geodesic(W, xi0, T, steps=128)
    g32, xi32 = geodesic(W.float(), xi0.float(), T.float(), steps=128)
    assert g32.dtype == torch.float32
    torch.testing.assert_close(g32.double(), g64, rtol=0, atol=1e-4)
    looped = [geodesic(W[k], xi0[k], T[k], steps=128) for k in range(5)]
    torch.testing.assert_close(torch.stack([a for a, _ in looped]), g64)
    torch.testing.assert_close(torch.stack([b for _, b in looped]), xi64)
    # one metric, many twists
    gb, _ = geodesic(W[0], xi0, 1.0, steps=16)
    assert gb.shape == (5, 4, 4)
    g2, _ = geodesic(W[:1].expand(2, 3, 6, 6), xi0[:3], 1.0, steps=4)
    assert g2.shape == (2, 3, 4, 4)


def test_geodesic_is_autonomous_flow(gen):
    """Flow property: going T1 then T2 (restarted from the reached twist) equals going T1 + T2."""
    W = metrics.sample("WB", 2, gen)
    xi0 = torch.randn(2, 6, generator=gen, dtype=torch.float64)
    g1, xi1 = geodesic(W, xi0, 0.4, steps=200)
    g2, xi2 = geodesic(W, xi1, 0.6, steps=300)
    g, xi = geodesic(W, xi0, 1.0, steps=500)
    torch.testing.assert_close(g1 @ g2, g, rtol=0, atol=1e-10)
    torch.testing.assert_close(xi2, xi, rtol=0, atol=1e-10)
    # and the covariant acceleration of the computed curve vanishes: xi_dot = W^-1 ad(xi)^T W xi
    _, path = geodesic_path(W, xi0, 1.0, steps=400)
    h = 1.0 / 400
    xi_dot = (path[:, 2:] - path[:, :-2]) / (2 * h)
    torch.testing.assert_close(xi_dot, LeviCivita(W[:, None]).euler_poincare(path[:, 1:-1]), rtol=1e-3, atol=1e-3)


def test_bad_input():
    W = metrics.W0(1.0, 1.0)
    xi = torch.ones(6, dtype=torch.float64)
    with pytest.raises(ValueError, match="steps"):
        geodesic(W, xi, 1.0, steps=0)
    with pytest.raises(ValueError, match="T must be"):
        geodesic(W, xi, -1.0)
    with pytest.raises(ValueError, match="NaN"):
        geodesic(W, xi * float("nan"), 1.0)
    with pytest.raises(ValueError, match="xi0 must have shape"):
        geodesic(W, xi[:4], 1.0)
    with pytest.raises(ValueError, match="not positive definite"):
        geodesic(-W, xi, 1.0)
    with pytest.raises(ValueError, match="dtype"):
        geodesic(W, xi.float(), 1.0)


@pytest.mark.parametrize("family", ["WH", "WCB"])
def test_default_is_accurate_to_1e9(family, gen):
    """Without ``steps`` the end pose is accurate to ~1e-9 relative on an ordinary case (|xi0| T = 1.2,
    where the old fixed 64 steps were off by ~1e-6 to 1e-4); ``steps=`` keeps the fixed-step form."""
    W = metrics.sample(family, 3, generator=gen).double()
    xi0 = torch.randn(3, 6, generator=gen, dtype=torch.float64)
    xi0 = 0.6 * xi0 / xi0.norm(dim=-1, keepdim=True)
    T = 2.0
    g_ref, xi_ref = geodesic(W, xi0, T, steps=4096)
    g, xi = geodesic(W, xi0, T)
    assert float(pose_error(g, g_ref).max()) / 1.2 <= 1e-9
    assert float((xi - xi_ref).norm(dim=-1).max()) / 0.6 <= 1e-9
    g64, _ = geodesic(W, xi0, T, steps=16)  # the fixed-step form is still there (and coarser)
    assert float(pose_error(g64, g_ref).max()) > 10 * float(pose_error(g, g_ref).max())
    g_loose, _ = geodesic(W, xi0, T, rtol=1e-5)
    assert 1e-12 < float(pose_error(g_loose, g_ref).max()) / 1.2 <= 1e-5


def test_adaptive_input_and_rounding_floor():
    W = metrics.W0(1.0, 2.0)
    xi = torch.tensor([0.3, -0.2, 0.1, 0.5, 0.0, 0.2], dtype=torch.float64)
    with pytest.raises(ValueError, match="not both"):
        geodesic(W, xi, 1.0, steps=8, rtol=1e-6)
    with pytest.raises(ValueError, match="rtol must be a number > 0"):
        geodesic(W, xi, 1.0, rtol=0.0)
    g0, _ = geodesic(W, torch.zeros(6, dtype=torch.float64), 1.0)  # at rest: exact at once
    torch.testing.assert_close(g0, torch.eye(4, dtype=torch.float64), rtol=0, atol=0)
    g32, _ = geodesic(W.float(), xi.float(), 1.0)  # float32's default (1e-5) is reached
    g64, _ = geodesic(W, xi, 1.0)
    assert float(pose_error(g32.double(), g64)) <= 1e-5 * float(xi.norm())
    with pytest.warns(RuntimeWarning, match="rounding of torch.float32"):
        geodesic(W.float(), xi.float(), 3.0, rtol=1e-12)
