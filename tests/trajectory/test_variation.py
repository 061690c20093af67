"""The Euler-Lagrange residual is the gradient of the energy: first-variation identity, and the
Hamiltonian identity d/dt H_s = <E_s, V>_W (docs/design.md, "The mathematics")."""
import numpy as np
import pytest
import torch

from se3gym.geometry import metrics
from se3gym.trajectory import TwistPolynomial, jets

from _traj_helpers import tensor, variation

FAMILIES = metrics.FAMILIES


def _metric(family: str, seed: int) -> torch.Tensor:
    return metrics.sample(family, 1, torch.Generator().manual_seed(seed))[0]


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((6, n))
    out[:, :x.shape[1]] = x
    return out


def _first_variation(W, s, seed, drop_curvature=False, flip=False):
    """Return (dJ/deps by autograd of the exact energy, 2 (-1)^s int <E_s, z>_W dt)."""
    rng = np.random.default_rng(seed)
    T = float(rng.uniform(0.6, 2.5))
    a = rng.normal(size=(6, 4)) * 0.7            # xi of degree 3
    p = rng.normal(size=(6, 2))                  # z = (t (T - t))^s p, p of degree 1
    z, dxi = variation(a, p, T, s)
    N = max(a.shape[1], dxi.shape[1])
    assert N - 1 <= 12
    eps = torch.zeros((), dtype=torch.float64, requires_grad=True)
    poly = TwistPolynomial.from_normalized(tensor(_pad(a, N)) + eps * tensor(_pad(dxi, N)), T)
    lhs = torch.autograd.grad(poly.energy(W, s), eps)[0]

    nodes, weights = jets.gauss_legendre(48, torch.float64)  # exact: degree of <E_s, z> <= 24 + 7
    xi = TwistPolynomial.from_normalized(tensor(a), T)
    if drop_curvature or flip:
        Y = xi.covariant_derivatives(W, 2 * s - 1, tau=nodes)
        E = Y[2 * s - 1]
        if flip:  # E_3 with the sign of R(nabla^2 V, nabla V) V flipped
            metric = jets.Metric(W[None])
            cs = lambda x, y: jets.curvature_sum([(x[None], y[None])], Y[0][None], metric)[0]
            E = E + cs(Y[3], Y[0]) + cs(Y[2], Y[1])
    else:
        E = xi.el_residual(W, s, tau=nodes)
    zz = TwistPolynomial.from_normalized(tensor(z), T).twist(tau=nodes)
    rhs = 2.0 * (-1) ** s * T * (weights * ((E @ W) * zz).sum(-1)).sum()
    return lhs, rhs


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("s", [1, 2, 3])
def test_first_variation_identity(family, s):
    for seed in range(2):
        lhs, rhs = _first_variation(_metric(family, seed), s, seed)
        rel = float((lhs - rhs).abs() / lhs.abs())
        assert rel <= 1e-6, (family, s, seed, float(lhs), float(rhs))


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("s", [2, 3])
def test_first_variation_fails_without_curvature(family, s):
    W = _metric(family, 0)
    lhs, rhs = _first_variation(W, s, 0)
    good = float((lhs - rhs).abs() / lhs.abs())
    lhs, bad_rhs = _first_variation(W, s, 0, drop_curvature=True)
    bad = float((lhs - bad_rhs).abs() / lhs.abs())
    assert bad > 1e-5 and bad > 1e4 * good, (family, s, good, bad)


@pytest.mark.parametrize("family", ["WB", "WCB"])
def test_first_variation_fails_with_flipped_sign(family):
    lhs, rhs = _first_variation(_metric(family, 0), 3, 0, flip=True)
    assert float((lhs - rhs).abs() / lhs.abs()) > 1e-3


def _hamiltonian(Y, W, s):
    ip = lambda x, y: (x * (y @ W)).sum(-1)
    if s == 2:
        return ip(Y[2], Y[0]) - 0.5 * ip(Y[1], Y[1])
    return ip(Y[4], Y[0]) - ip(Y[3], Y[1]) + 0.5 * ip(Y[2], Y[2])


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("s", [2, 3])
def test_hamiltonian_identity(family, s):
    """d/dt H_s = <E_s, V>_W along any curve; d/dt by autograd through the exact jets (t -> tau)
    and cross-checked by a 4th-order central difference."""
    g = torch.Generator().manual_seed(7)
    W = _metric(family, 3)
    T = torch.tensor(1.3, dtype=torch.float64)
    xi = TwistPolynomial.from_normalized(torch.randn(6, 7, generator=g, dtype=torch.float64) * 0.6, T)
    t = torch.linspace(0.1, 1.2, 9, dtype=torch.float64).requires_grad_(True)
    H = _hamiltonian(xi.covariant_derivatives(W, 2 * s - 2, t), W, s)
    dH = torch.autograd.grad(H.sum(), t)[0]
    E = xi.el_residual(W, s, t.detach())
    V = xi.twist(t.detach())
    rhs = (E * (V @ W)).sum(-1)
    scale = rhs.abs().max()
    torch.testing.assert_close(dH / scale, rhs / scale, rtol=0, atol=1e-11)

    h = 1e-3
    Hs = [_hamiltonian(xi.covariant_derivatives(W, 2 * s - 2, t.detach() + k * h), W, s) for k in (-2, -1, 1, 2)]
    fd = (Hs[0] - 8 * Hs[1] + 8 * Hs[2] - Hs[3]) / (12 * h)
    torch.testing.assert_close(fd / scale, rhs / scale, rtol=0, atol=1e-7)
    # it is not trivially satisfied: H_s changes along the curve, and the plain time derivative
    # xi^(2s-1) in place of nabla^{2s-1} V breaks it. (The curvature terms are invisible here:
    # <R(x, y) V, V>_W = 0 by skew-symmetry; the first-variation test covers them.)
    assert float(dH.abs().max() / scale) > 1e-2
    wrong = (xi.twist(t.detach(), 2 * s - 1) * (V @ W)).sum(-1)
    assert float((dH - wrong).abs().max() / scale) > 1e-2
