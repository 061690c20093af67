"""BVP-Opt: the first-order EL system, convergence, agreement with the optimizer, budgets."""
import numpy as np
import pytest
import torch

from se3gym.geometry import LeviCivita, metrics, se3
from se3gym.solvers import bvp_opt, optimize
from se3gym.solvers._guess import decoupled_guess
from se3gym.solvers.bvp import _System
from se3gym.trajectory import Boundary

F64 = torch.float64
EYE = torch.eye(4, dtype=F64)


@pytest.fixture
def problem(gen):
    W = metrics.sample("WH", 1, generator=gen, dtype=F64)[0]
    g = se3.exp(torch.tensor([0.9, -0.4, 0.3, 1.0, 0.5, -0.4], dtype=F64))
    b = Boundary(EYE, g, xi0=torch.tensor([0.3, 0.2, -0.1, 0.3, 0.0, 0.2], dtype=F64))
    return b, W


def test_system_jacobian_matches_differences(problem):
    b, W = problem
    sys_ = _System(b, W, 3, 100)
    x, y = sys_.initial(decoupled_guess(b, W, 2.5, 3, 12), 5)
    J = sys_.fun_jac(x, y)
    fd = np.zeros_like(J)
    for j in range(y.shape[0]):
        e = np.zeros_like(y)
        e[j] = 1e-6
        fd[:, j, :] = (sys_.fun(x, y + e) - sys_.fun(x, y - e)) / 2e-6
    assert np.abs(J - fd).max() < 1e-5 * max(1.0, np.abs(J).max())
    # the boundary residual vanishes on the exact boundary data
    assert sys_.bc(y[:, 0], y[:, -1])[:12] == pytest.approx(np.zeros(12), abs=1e-9)


def test_s1_system_is_euler_poincare(gen):
    """For s = 1 the highest derivative row is the geodesic equation W xi_dot = ad(xi)^T W xi."""
    W = metrics.sample("WCB", 1, generator=gen, dtype=F64)[0]
    b = Boundary(EYE, se3.exp(torch.tensor([0.2, 0.1, 0.0, 0.5, 0.0, 0.1], dtype=F64)))
    sys_ = _System(b, W, 1, 100)
    y = np.zeros((sys_.n, 4))
    xi = torch.randn(4, 6, generator=gen, dtype=F64)
    y[:6] = xi.T.numpy()
    y[6:15] = np.eye(3).reshape(9, 1)
    f = sys_.fun(np.zeros(4), y)
    expect = LeviCivita(W).euler_poincare(xi)
    np.testing.assert_allclose(f[:6].T, expect.numpy(), rtol=0, atol=1e-12)


def test_converges_and_agrees_with_the_optimizer(problem):
    b, W = problem
    plan, rep = bvp_opt(b, W, 3, 2.5, degree=12, n_mesh=33)
    assert rep.success, rep.reason
    assert 0 < rep.iterations <= 100
    assert rep.pose_error < 1e-6
    _, ref = optimize(b, W, 3, 2.5, degree=12, n_steps=64)
    # the EL solution and the direct minimiser are the same curve: same energy
    assert rep.energy == pytest.approx(ref.energy, rel=1e-4)
    torch.testing.assert_close(plan.twist(torch.zeros(1, dtype=F64))[0], b.xi0, rtol=0, atol=1e-12)


def test_small_budgets_are_reported_failures(problem):
    b, W = problem
    _, rep = bvp_opt(b, W, 3, 2.5, max_iter=1)
    assert not rep.success and "budget" in rep.reason
    _, rep = bvp_opt(b, W, 3, 2.5, n_mesh=9, max_nodes=10, tol=1e-10)
    assert not rep.success and "nodes" in rep.reason


def test_bad_input(problem):
    b, W = problem
    with pytest.raises(ValueError, match="fixed duration"):
        bvp_opt(b, W, 3)
    with pytest.raises(ValueError, match="T must be"):
        bvp_opt(b, W, 3, -1.0)
    with pytest.raises(ValueError, match="max_iter"):
        bvp_opt(b, W, 3, 2.0, max_iter=0)


def test_a_non_finite_solution_is_a_reported_failure_with_a_finite_plan(problem):
    """A diverged solve_bvp can return a solution whose twist holds NaN: the fit must not raise
    (it once did, 'coeffs contains NaN or Inf'); the initial plan comes back with the reason."""
    from se3gym.solvers.bvp import _plan_of

    b, W = problem
    start = decoupled_guess(b, W, 2.5, 3, 12)
    plan, why = _plan_of(lambda t: np.full((48, np.size(t)), np.nan), start, b, 2.5, 3, 12)
    assert plan is start and "not finite" in why
    plan, why = _plan_of(None, start, b, 2.5, 3, 12)
    assert plan is start and why == ""
    # a finite solution is fitted: the fit of the start's own twist reproduces the start
    sol = lambda t: np.concatenate([start.twist(torch.as_tensor(t, dtype=F64)).T.numpy(), np.zeros((42, np.size(t)))])
    plan, why = _plan_of(sol, start, b, 2.5, 3, 12)
    assert why == "" and torch.allclose(plan.normalized, start.normalized, atol=1e-8)
