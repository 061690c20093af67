"""BVP-NN: exact network jets, training lowers the loss, determinism, bad input."""
import math

import pytest
import torch

from se3gym.geometry import metrics, se3
from se3gym.solvers import bvp_nn
from se3gym.solvers._taylor_mlp import TaylorMLP
from se3gym.trajectory import Boundary, TwistPolynomial

F64 = torch.float64
EYE = torch.eye(4, dtype=F64)


def test_taylor_jets_equal_nested_autograd():
    torch.manual_seed(0)
    net = TaylorMLP(16, 3, F64)
    u = torch.linspace(-1, 1, 7, dtype=F64, requires_grad=True)
    jets = net(u, 5)

    def plain(x):
        h = x[:, None]
        for i, layer in enumerate(net.layers):
            h = layer(h)
            h = torch.tanh(h) if i < len(net.layers) - 1 else h
        return h

    c = torch.randn(6, generator=torch.Generator().manual_seed(1), dtype=F64)
    ref = [plain(u) @ c]  # a scalar combination keeps nested autograd linear in the order
    for _ in range(5):
        ref.append(torch.autograd.grad(ref[-1].sum(), u, create_graph=True)[0])
    torch.testing.assert_close(jets @ c, torch.stack(ref), rtol=0, atol=1e-11)


@pytest.fixture
def problem(gen):
    W = metrics.sample("WC", 1, generator=gen, dtype=F64)[0]
    g = se3.exp(torch.tensor([0.7, -0.4, 0.3, 1.0, 0.5, -0.4], dtype=F64))
    xiT = torch.tensor([0.2, 0.0, -0.1, 0.3, 0.1, 0.0], dtype=F64)
    return Boundary(EYE, g, xiT=xiT), W


def test_training_lowers_the_loss_and_returns_a_finite_plan(problem):
    b, W = problem
    state = torch.random.get_rng_state()
    plan, rep = bvp_nn(b, W, 3, 2.0, width=24, depth=2, steps=40, lr=1e-2, n_points=24, n_steps=32)
    assert torch.equal(torch.random.get_rng_state(), state)  # the global RNG is untouched
    h = rep.loss_history
    assert len(h) == rep.iterations == 40
    assert h[-1] < 0.97 * h[0]  # the start is already a good plan; training improves on it
    assert rep.pose_error < 1e-3
    assert isinstance(plan, TwistPolynomial) and bool(torch.isfinite(plan.normalized).all())
    assert all(math.isfinite(v) for v in (rep.pose_error, rep.energy, rep.el_residual))
    # twist boundary data hold by construction
    torch.testing.assert_close(plan.twist(torch.full((1,), 2.0, dtype=F64))[0], b.xiT, rtol=0, atol=1e-10)
    _, rep2 = bvp_nn(b, W, 3, 2.0, width=24, depth=2, steps=40, lr=1e-2, n_points=24, n_steps=32)
    assert rep2.loss_history == h  # same seed, same run
    _, rep3 = bvp_nn(b, W, 3, 2.0, width=24, depth=2, steps=5, lr=1e-2, n_points=24, n_steps=32, seed=1)
    assert rep3.loss_history[1:] != h[1:5]


def test_bad_input(problem):
    b, W = problem
    with pytest.raises(ValueError, match="fixed duration"):
        bvp_nn(b, W, 3)
    with pytest.raises(ValueError, match="steps"):
        bvp_nn(b, W, 3, 2.0, steps=0)
    with pytest.raises(ValueError, match="lr"):
        bvp_nn(b, W, 3, 2.0, lr=-1.0)
    with pytest.raises(ValueError, match="T must be"):
        bvp_nn(b, W, 3, 0.0)
