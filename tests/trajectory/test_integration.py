"""Pose integration: Magnus-4 convergence order, Euler product, consistency of poses/end_pose."""
import math

import pytest
import torch

from se3gym.geometry import se3
from se3gym.trajectory import TwistPolynomial, integrate

F64 = torch.float64


def _err(g, ref):
    return se3.log(se3.inverse(ref) @ g, check=False).norm(dim=-1)


def _poly(gen, batch=(3,)):
    a = torch.randn(batch + (6, 6), generator=gen, dtype=F64)
    return TwistPolynomial.from_normalized(a, torch.tensor([0.7, 1.3, 2.0], dtype=F64)[: batch[0]])


def test_magnus4_is_fourth_order_and_beats_euler(gen):
    poly = _poly(gen)
    ref = poly.end_pose(4096)
    steps = [8, 16, 32, 64]
    em = torch.stack([_err(poly.end_pose(n), ref) for n in steps])     # (4, 3)
    ee = torch.stack([_err(poly.end_pose(n, "euler"), ref) for n in steps])
    rm = em[:-1] / em[1:]
    re = ee[:-1] / ee[1:]
    assert float(rm[-1].min()) > 14.0 and float(rm[-1].max()) < 18.0, rm
    assert float(re[-1].min()) > 1.8 and float(re[-1].max()) < 2.2, re
    assert bool((em < ee).all())
    # the textbook bracket sign [xi_2, xi_1] (for Y' = A Y) is only second order here
    def wrong(n):
        k = torch.arange(n, dtype=F64)
        c = math.sqrt(3) / 6
        x1 = poly.twist(tau=(k + 0.5 - c) / n)
        x2 = poly.twist(tau=(k + 0.5 + c) / n)
        h = (poly.T / n)[:, None, None]
        from se3gym.geometry import bracket
        om = 0.5 * h * (x1 + x2) + math.sqrt(3) / 12 * h * h * bracket(x2, x1)
        return integrate.product(se3.exp(om))
    ew = torch.stack([_err(wrong(n), ref) for n in (32, 64)])
    assert float((ew[0] / ew[1]).max()) < 6.0


def test_constant_twist_is_exact(gen):
    xi = torch.randn(6, generator=gen, dtype=F64)
    poly = TwistPolynomial.from_normalized(xi[:, None], 1.7)
    want = se3.exp(1.7 * xi)
    for method in ("euler", "magnus4"):
        torch.testing.assert_close(poly.end_pose(5, method), want, rtol=1e-12, atol=1e-12)
        g = poly.poses(5, method)
        torch.testing.assert_close(g[3], se3.exp(1.7 * 3 / 5 * xi), rtol=1e-12, atol=1e-12)


def test_poses_and_end_pose_agree_and_start_at_g0(gen, dtype):
    poly = _poly(gen).to(dtype)
    g0 = se3.exp(torch.randn(3, 6, generator=gen, dtype=dtype))
    for method in ("euler", "magnus4"):
        g = poly.poses(13, method)  # odd number of steps exercises the tree product's carry
        assert g.shape == (3, 14, 4, 4)
        torch.testing.assert_close(g[:, 0], torch.eye(4, dtype=dtype).expand(3, 4, 4))
        tol = 1e-4 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(g[:, -1], poly.end_pose(13, method), rtol=tol, atol=tol)
        gg = poly.poses(13, method, g0=g0)
        torch.testing.assert_close(gg, g0[:, None] @ g, rtol=tol, atol=tol)
        torch.testing.assert_close(poly.end_pose(13, method, g0=g0), g0 @ g[:, -1], rtol=tol, atol=tol)
        assert bool(se3.is_pose(g).all())


def test_increments_and_product_shapes(gen):
    poly = TwistPolynomial.from_normalized(torch.randn(2, 4, 6, 3, generator=gen, dtype=F64), 1.0)
    assert poly.increments(7).shape == (2, 4, 7, 6)
    steps = se3.exp(poly.increments(7))
    loop = steps[..., 0, :, :]
    for k in range(1, 7):
        loop = loop @ steps[..., k, :, :]
    torch.testing.assert_close(integrate.product(steps), loop, rtol=1e-13, atol=1e-13)


def test_end_pose_gradients(gen):
    a = (torch.randn(2, 6, 4, generator=gen, dtype=F64) * 0.5).requires_grad_(True)
    T = torch.tensor([0.9, 1.5], dtype=F64, requires_grad=True)
    f = lambda a, T: TwistPolynomial.from_normalized(a, T).end_pose(6)
    assert torch.autograd.gradcheck(f, (a, T))


@pytest.mark.parametrize("batch", [3, 200])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 16, 17, 64])
def test_pose_scans_equal_the_sequential_product(gen, n, batch):
    """poses() multiplies the steps by doubling (small batches) or in ~sqrt(N) chunks (large);
    every grid pose equals the plain left-to-right product of the step exponentials, from I and
    from a batch of starts g0."""
    from se3gym.trajectory.integrate import _SMALL_SCAN

    a = torch.randn(batch, 6, 6, generator=gen, dtype=F64)
    poly = TwistPolynomial.from_normalized(a, 0.5 + torch.rand(batch, generator=gen, dtype=F64))
    assert (n * batch > _SMALL_SCAN) == (batch == 200 and n >= 64)  # both paths are exercised
    steps = se3.exp(poly.increments(n))  # (batch, n, 4, 4)
    g0 = se3.exp(torch.randn(batch, 6, generator=gen, dtype=F64))
    for start in (None, g0):
        loop = [torch.eye(4, dtype=F64).expand(batch, 4, 4) if start is None else start]
        for k in range(n):
            loop.append(loop[-1] @ steps[:, k])
        want = torch.stack(loop, 1)
        torch.testing.assert_close(poly.poses(n, g0=start), want, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(poly.end_pose(n, g0=start), want[:, -1], rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("every", [2, 4, 16])
def test_coarse_pose_planes_are_the_fine_grid_every_kth_pose(gen, every):
    """``pose_planes(..., every=k)`` (the refinement's Jacobian grid) keeps every k-th pose of the
    full grid, from the start to the end pose, with the steps between two multiplied as a tree."""
    n, batch = 64, 5
    poly = TwistPolynomial.from_normalized(torch.randn(batch, 6, 6, generator=gen, dtype=F64),
                                           0.5 + torch.rand(batch, generator=gen, dtype=F64))
    g0 = se3.exp(torch.randn(batch, 6, generator=gen, dtype=F64))
    for start in (None, g0):
        R, d = integrate.pose_planes(poly, n, g0=start)
        Rc, dc = integrate.pose_planes(poly, n, g0=start, every=every)
        assert Rc.shape == (3, 3, n // every + 1, batch) and dc.shape == (3, n // every + 1, batch)
        torch.testing.assert_close(Rc, R[:, :, ::every], rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(dc, d[:, ::every], rtol=1e-13, atol=1e-13)
    with pytest.raises(ValueError, match="every=5 does not divide n_steps=64"):
        integrate.pose_planes(poly, n, every=5)


def test_refinement_jacobian_stride():
    from se3gym.generator.refine import jacobian_stride

    assert [jacobian_stride(n) for n in (4, 16, 32, 64, 100, 128, 33)] == [1, 1, 2, 4, 5, 8, 1]


def test_a_curve_with_only_a_twist_method_integrates_like_the_polynomial(gen):
    """The integrators accept any curve with ``twist(tau=...)``, ``T``, ``shape``, ``dtype``
    (the PINN baseline's network curve): the same increments as the polynomial itself."""
    poly = _poly(gen, (1,))[0]

    class Curve:
        T, shape, dtype = poly.T, poly.shape, poly.dtype

        def twist(self, tau):
            return poly.twist(tau=tau)

    for method in ("euler", "magnus4"):
        torch.testing.assert_close(integrate.increments(Curve(), 9, method), poly.increments(9, method),
                                   rtol=1e-13, atol=1e-13)
