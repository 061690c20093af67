import pytest
import torch

from se3gym.generator.plan import _flatten, _refine
from se3gym.generator.refine import gauss_newton
from se3gym.trajectory import _kernels, pose_error

from _gen_helpers import problems, tiny_model


@pytest.fixture(scope="module")
def model():
    return tiny_model(perturb=0.02)


def test_linearized_jacobian_matches_autograd(model):
    """One Gauss-Newton step from the same point with either Jacobian: the linearized one is the
    first variation with Simpson quadrature, so both steps agree to the quadrature error."""
    ps = problems("WCB", "MM", 3)
    bd, W = _flatten(ps.boundary(), ps.W, torch.Size([3]))
    with torch.no_grad():
        out = model.raw(bd, W)
    steps = [_refine(model, out, bd, W, tol=0.0, max_iter=1, jacobian=j)[0].c - out["c"] for j in ("linearized", "autograd")]
    rel = (steps[0] - steps[1]).norm() / steps[1].norm()
    assert float(rel) < 1e-3


@pytest.mark.parametrize("variant", ["hard", "start"])
def test_refinement_converges_and_keeps_boundary_data(dtype, variant):
    m = tiny_model(variant, perturb=0.02)
    ps = problems("WC", "MM", 6, dtype=dtype)
    bd = ps.boundary()
    poly, info = m.plan(bd, ps.W, refine=True, return_info=True, tol=1e-10)
    assert info.refined and bool(info.converged.all())
    assert float(info.pose_error.max()) <= 1e-10 < float(info.raw_pose_error.min())
    assert 1 <= info.max_iterations <= 20
    # independent measurement of the refined plan (float64, the plan's integrator)
    from se3gym.geometry import se3

    p64 = poly.to(torch.float64)
    goal = se3.exp(se3.log(bd.relative().double(), check=False))  # re-orthonormalised float32 goal
    W64 = ps.W.double()
    pe = pose_error(p64.end_pose(m.cfg.n_steps), goal, 0.5 * (W64 + W64.transpose(-1, -2)))
    assert float(pe.max()) < (1e-8 if dtype == torch.float32 else 1e-9)
    raw = m.plan(bd, ps.W)
    ends = torch.tensor([0.0, 1.0], dtype=dtype)
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-9)
    for k, (start, end) in enumerate(((ps.xi0, ps.xiT), (ps.dxi0, ps.dxiT))):
        torch.testing.assert_close(poly.twist(tau=ends, order=k)[:, 0], start, **tol)
        if variant == "hard":
            torch.testing.assert_close(poly.twist(tau=ends, order=k)[:, 1], end, **tol)
    torch.testing.assert_close(poly.T, raw.T)
    assert float((poly.normalized - raw.normalized).abs().max()) > 1e-6  # it did move


def test_gauss_newton_minimum_norm_step():
    """An affine end pose in c: one undamped step lands on the minimum-norm solution."""
    from se3gym.geometry import se3

    torch.manual_seed(0)
    # a0 = 0, M = identity on 1 coefficient column, T = 1: xi constant = c, end pose exp(c)
    M = torch.eye(1, dtype=torch.float64)
    a0 = torch.zeros(2, 6, 1, dtype=torch.float64)
    target = se3.exp(torch.tensor([[0.1, -0.2, 0.05, 0.3, 0.1, -0.2], [0.0, 0.0, 0.0, 0.5, 0.0, 0.0]], dtype=torch.float64))
    W = torch.eye(6, dtype=torch.float64).expand(2, 6, 6)
    res = gauss_newton(a0, M, torch.zeros(2, 6, 1, dtype=torch.float64), torch.ones(2, dtype=torch.float64),
                       target, W, 4, tol=1e-24, max_iter=6, mu0=0.0)
    torch.testing.assert_close(res.c[..., 0], se3.log(target), rtol=1e-10, atol=1e-12)
    assert bool(res.converged.all())


def test_no_refinement_reports_zero_iterations(model):
    ps = problems("W0", "RM", 4)
    _, info = model.plan(ps.boundary(), ps.W, return_info=True)
    assert not info.refined and int(info.iterations.max()) == 0
    torch.testing.assert_close(info.pose_error, info.raw_pose_error)


@pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba not installed")
@pytest.mark.parametrize("tol", [1e-6, 1e-10])
def test_compiled_refinement_equals_the_torch_loop(model, tol):
    """The per-problem compiled loop (generator/_refine_kernel.py) runs the torch iteration: the
    same iteration counts, the same coefficients and errors to rounding (float64)."""
    ps = problems("WCB", "MM", 24, seed=5)
    bd, W = _flatten(ps.boundary(), ps.W, torch.Size([24]))
    with torch.no_grad():
        out = model.raw(bd, W)
    compiled = _refine(model, out, bd, W, tol=tol, max_iter=20)[0]
    with _kernels.torch_paths():
        reference = _refine(model, out, bd, W, tol=tol, max_iter=20)[0]
    assert bool(reference.converged.all()) and int(reference.iterations.max()) >= 2
    assert torch.equal(compiled.iterations, reference.iterations)
    assert torch.equal(compiled.converged, reference.converged)
    torch.testing.assert_close(compiled.c, reference.c, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(compiled.initial_error, reference.initial_error, rtol=1e-9, atol=1e-14)
    torch.testing.assert_close(compiled.pose_error, reference.pose_error, rtol=1e-3, atol=1e-15)


@pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba not installed")
def test_compiled_refinement_rejects_a_worse_step_and_stops_at_max_iter():
    """A goal the polynomial cannot reach with a tiny damping start: the same accept/reject
    sequence on both paths, and max_iter respected."""
    from se3gym.geometry import se3

    M = torch.eye(1, dtype=torch.float64)
    a0 = torch.zeros(3, 6, 1, dtype=torch.float64)
    target = se3.exp(torch.tensor([[3.0, 0.1, 0.0, 0.3, 0.1, -0.2], [0.0, 2.9, 0.4, 0.5, 0.0, 0.0],
                                   [0.1, 0.1, 0.1, 0.0, 0.0, 0.1]], dtype=torch.float64))
    W = torch.diag(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], dtype=torch.float64)).expand(3, 6, 6)
    args = (a0, M, torch.zeros(3, 6, 1, dtype=torch.float64), torch.ones(3, dtype=torch.float64), target, W, 4)
    res = gauss_newton(*args, tol=1e-30, max_iter=3, mu0=1e-3)
    with _kernels.torch_paths():
        ref = gauss_newton(*args, tol=1e-30, max_iter=3, mu0=1e-3)
    assert torch.equal(res.iterations, ref.iterations) and int(res.iterations.max()) == 3
    torch.testing.assert_close(res.c, ref.c, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(res.pose_error, ref.pose_error, rtol=1e-9, atol=1e-15)
