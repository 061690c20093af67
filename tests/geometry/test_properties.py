"""Property tests of the group (hypothesis): over random batch shapes, seeds and three regimes of
rotation angle (near the identity, generic, near pi), float64 and float32.

- exp/log round trips on SE(3);
- Ad is a homomorphism, ``Ad(g h) = Ad(g) Ad(h)``, and ``g exp(xi) g^-1 = exp(Ad(g) xi)``;
- BCH to third order: ``log(exp X exp Y) = X + Y + [X,Y]/2 + ([X,[X,Y]] + [Y,[Y,X]])/12 + O(eps^4)``;
- left invariance of a metric's energy: a curve and its left translate ``h g(t)`` have the same body
  twists, so the same ``<xi, xi>_W`` at every sample.
"""
import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from se3gym.geometry import Ad, bracket, metrics, se3

SHAPES = st.sampled_from([(), (1,), (5,), (2, 3)])
REGIMES = st.sampled_from(["identity", "generic", "near_pi"])
DTYPES = st.sampled_from([torch.float64, torch.float32])
SEEDS = st.integers(0, 2**31 - 1)
SETTINGS = settings(max_examples=40, deadline=None, derandomize=True)


def twists(shape, regime: str, seed: int, dtype) -> torch.Tensor:
    """(..., 6) twists whose rotation angle lies in the regime (the translation part of unit size)."""
    g = torch.Generator().manual_seed(seed)
    xi = torch.randn(shape + (6,), generator=g, dtype=torch.float64)
    axis = xi[..., :3] / xi[..., :3].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    u = torch.rand(shape + (1,), generator=g, dtype=torch.float64)
    angle = {"identity": 1e-6 * u, "generic": 0.1 + 2.5 * u, "near_pi": math.pi - 1e-3 * (0.05 + u)}[regime]
    return torch.cat((axis * angle, xi[..., 3:]), -1).to(dtype)


def tol(dtype) -> float:
    return 1e-9 if dtype == torch.float64 else 2e-3


@SETTINGS
@given(SHAPES, REGIMES, SEEDS, DTYPES)
def test_exp_log_round_trip(shape, regime, seed, dtype):
    xi = twists(shape, regime, seed, dtype)
    g = se3.exp(xi)
    assert g.shape == shape + (4, 4) and g.dtype == dtype
    back = se3.log(g)
    # near pi the float32 log recovers the pose, not necessarily the same twist: compare poses too
    torch.testing.assert_close(se3.exp(back), g, rtol=0, atol=tol(dtype) * 10)
    if regime != "near_pi" or dtype == torch.float64:
        atol = tol(dtype) * (1e3 if regime == "near_pi" else 10)  # log's axis near pi: sqrt of rounding
        torch.testing.assert_close(back, xi, rtol=0, atol=atol)


@SETTINGS
@given(SHAPES, REGIMES, REGIMES, SEEDS, DTYPES)
def test_adjoint_is_a_homomorphism(shape, r1, r2, seed, dtype):
    g, h = se3.exp(twists(shape, r1, seed, dtype)), se3.exp(twists(shape, r2, seed + 1, dtype))
    a = tol(dtype) * 20
    torch.testing.assert_close(Ad(g @ h), Ad(g) @ Ad(h), rtol=0, atol=a)
    torch.testing.assert_close(Ad(se3.inverse(g)), torch.linalg.inv(Ad(g)), rtol=0, atol=a)
    xi = twists(shape, "generic", seed + 2, dtype)
    lhs = g @ se3.exp(xi) @ se3.inverse(g)
    rhs = se3.exp((Ad(g) @ xi.unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(lhs, rhs, rtol=0, atol=a)


@SETTINGS
@given(SHAPES, SEEDS, st.sampled_from([3e-2, 1e-2, 3e-3]))
def test_bch_to_third_order(shape, seed, eps):
    gen = torch.Generator().manual_seed(seed)
    X = eps * torch.nn.functional.normalize(torch.randn(shape + (6,), generator=gen, dtype=torch.float64), dim=-1)
    Y = eps * torch.nn.functional.normalize(torch.randn(shape + (6,), generator=gen, dtype=torch.float64), dim=-1)
    Z = se3.log(se3.exp(X) @ se3.exp(Y))
    XY = bracket(X, Y)
    third = X + Y + 0.5 * XY + (bracket(X, XY) + bracket(Y, bracket(Y, X))) / 12.0
    err3 = (Z - third).norm(dim=-1)
    err2 = (Z - (X + Y + 0.5 * XY)).norm(dim=-1)
    assert float(err3.max()) <= 0.2 * eps**4 + 1e-15  # the next term is [Y,[X,[X,Y]]]/24 <= eps^4/24 ...
    assert bool((err3 <= err2 + 1e-18).all())  # ... and the third-order terms are not noise


@SETTINGS
@given(st.sampled_from(metrics.FAMILIES), SEEDS, REGIMES)
def test_left_translation_keeps_body_twists_and_energy(family, seed, regime):
    gen = torch.Generator().manual_seed(seed)
    W = metrics.sample(family, 1, generator=gen).double()[0]
    h = se3.exp(twists((), regime, seed, torch.float64))
    g0 = se3.exp(twists((), "generic", seed + 1, torch.float64))
    xi = twists((), "generic", seed + 2, torch.float64)
    dt = 1e-3
    t = torch.arange(0.0, 1.0, 0.1, dtype=torch.float64)
    path = g0 @ se3.exp(t[:, None] * xi)  # (10, 4, 4) a curve with constant body twist xi
    step = se3.exp(dt * xi)

    def body_twist(curve):  # log(g(t)^-1 g(t + dt)) / dt, from poses only
        return se3.log(se3.inverse(curve) @ (curve @ step)) / dt

    b, bh = body_twist(path), body_twist(h @ path)
    torch.testing.assert_close(bh, b, rtol=0, atol=1e-9)
    energy = lambda x: torch.einsum("...i,ij,...j->...", x, W, x)  # noqa: E731
    torch.testing.assert_close(energy(bh), energy(b), rtol=1e-9, atol=0)
    torch.testing.assert_close(b, xi.expand_as(b), rtol=0, atol=1e-9)
