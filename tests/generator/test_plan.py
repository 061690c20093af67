import warnings

import pytest
import torch

from se3gym.generator import OutOfDistributionWarning
from se3gym.trajectory import Boundary

from _gen_helpers import problems, tiny_model


@pytest.fixture(scope="module")
def model():
    return tiny_model(perturb=0.02)


@pytest.mark.parametrize("shape", [(), (1,), (3,), (2, 3)])
def test_batch_shapes(model, shape):
    n = max(1, torch.Size(shape).numel())
    ps = problems("WH", "MM", n)
    bd = ps.boundary()
    bd = Boundary(*(getattr(bd, k).reshape(shape + getattr(bd, k).shape[1:]) for k in ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT")))
    W = ps.W.reshape(shape + (6, 6))
    poly, info = model.plan(bd, W, return_info=True)
    assert poly.shape == shape and info.pose_error.shape == shape and info.ood.shape == shape
    flat = model.plan(ps.boundary(), ps.W)
    torch.testing.assert_close(poly.normalized.reshape(n, 6, -1), flat.normalized, rtol=1e-6, atol=1e-8)


def test_shared_metric_broadcasts(model):
    ps = problems("W0", "RR", 4)
    W = ps.W[0]
    a = model.plan(ps.boundary(), W)
    b = model.plan(ps.boundary(), W.expand(4, 6, 6))
    torch.testing.assert_close(a.normalized, b.normalized)


def test_in_distribution_is_quiet(model):
    ps = problems("WCB", "RM", 8, seed=5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", OutOfDistributionWarning)
        _, info = model.plan(ps.boundary(), ps.W, return_info=True)
    assert not bool(info.ood.any())


def test_far_goal_and_fast_boundary_are_flagged(model):
    ps = problems("W0", "MM", 4, seed=2)
    gT = ps.g.clone()
    gT[1, :3, 3] = torch.tensor([40.0, 0.0, 0.0], dtype=gT.dtype)  # far beyond the 3 m training ball
    xi0 = ps.xi0.clone()
    xi0[2, 3:] = torch.tensor([9.0, 0.0, 0.0], dtype=xi0.dtype)  # beyond v_max
    bd = Boundary(ps.boundary().g0, gT, xi0, ps.xiT, ps.dxi0, ps.dxiT)
    with pytest.warns(OutOfDistributionWarning, match="2 of 4"):
        poly, info = model.plan(bd, ps.W, return_info=True)
    assert info.ood.tolist() == [False, True, True, False]
    assert bool(info.flags["relative_pose"][1]) and bool(info.flags["boundary_rates"][2])
    assert bool(torch.isfinite(poly.normalized).all())  # flagged, still planned


def test_ill_conditioned_or_rescaled_metric_is_flagged(model):
    ps = problems("WB", "RR", 3, seed=3)
    W = ps.W.clone()
    W[0] = torch.diag(torch.tensor([1e-4, 1.0, 1.0, 1.0, 1.0, 50.0], dtype=W.dtype))
    W[1] = 1e3 * W[1]  # a metric in other units: the embedding leaves the training range
    with pytest.warns(OutOfDistributionWarning):
        _, info = model.plan(ps.boundary(), W, return_info=True)
    assert bool(info.flags["metric_condition"][0]) and bool(info.flags["metric"][1])
    assert not bool(info.ood[2])


@pytest.mark.parametrize("bad, msg", [
    (lambda ps: (ps.boundary(), ps.W.float()), "dtype"),
    (lambda ps: (ps.boundary(), ps.W[:, :5, :5]), r"\(\.\.\., 6, 6\)"),
    (lambda ps: (ps.boundary(), -ps.W), "positive definite"),
    (lambda ps: ("not a boundary", ps.W), "Boundary"),
    (lambda ps: (ps.boundary(), ps.W[:2]), "broadcast"),
])
def test_bad_input_raises(model, bad, msg):
    ps = problems("W0", "RR", 4)
    with pytest.raises(ValueError, match=msg):
        model.plan(*bad(ps))


@pytest.mark.parametrize("refine", [False, True])
def test_propose_is_the_plan_before_completion(model, refine):
    """Generator.propose returns (c, tau) whose completion is exactly Generator.plan's output; the
    residual hook changes the plan but keeps the boundary twist data exact."""
    ps = problems("WC", "MM", 3, seed=11)
    bd = ps.boundary()
    prop = model.propose(bd, ps.W, refine=refine, warn=False)
    n_out = model.cfg.network.n_out
    assert prop.c.shape == (3, 6, n_out) and prop.tau.shape == (3,) and prop.T.shape == (3,)
    expected, info = model.plan(bd, ps.W, refine=refine, return_info=True, warn=False)
    torch.testing.assert_close(prop.plan().normalized, expected.normalized, rtol=0, atol=0)
    torch.testing.assert_close(prop.T, expected.T, rtol=0, atol=0)
    torch.testing.assert_close(prop.info.pose_error, info.pose_error, rtol=0, atol=0)
    assert prop.info.refined is refine and bool(prop.info.finite.all())
    if refine:
        assert bool(prop.info.converged.all()) and int(prop.info.iterations.max()) >= 1
    moved = prop.plan(torch.full((6, n_out), 0.05), dtau=0.1)
    assert not torch.allclose(moved.normalized, expected.normalized) and bool((moved.T > expected.T).all())
    for order, end in ((0, "start"), (0, "end"), (1, "start"), (1, "end")):
        tau = torch.tensor([0.0 if end == "start" else 1.0], dtype=moved.dtype)
        got = moved.twist(tau=tau, order=order)[:, 0]
        torch.testing.assert_close(got, bd.derivative(order, end).expand_as(got), rtol=1e-5, atol=1e-5)


def test_propose_rejects_bad_input(model):
    ps = problems("W0", "RR", 2)
    with pytest.raises(ValueError, match="boundary must be"):
        model.propose("not a boundary", ps.W)
    with pytest.raises(ValueError, match="do not broadcast"):
        model.propose(ps.boundary(), ps.W[:1].expand(3, 6, 6))


@pytest.mark.parametrize("variant", ["hard", "soft", "start"])
@pytest.mark.parametrize("prior", [True, False])
def test_the_coefficient_map_is_the_completions_derivative(variant, prior):
    """``a = a0 + c @ M``: M (closed form for the hard variant, probed otherwise) reproduces the
    completed coefficients of random head outputs on every problem of a batch."""
    from se3gym.generator.plan import coefficient_map

    model = tiny_model(variant=variant, prior=prior)
    ps = problems("WC", "MM", 3, seed=8)
    bd = ps.boundary()
    with torch.no_grad():
        out = model.raw(bd.to(torch.float32), ps.W.float())
    T, log_g = out["T"].double(), out["log_g"].double()
    zeros = torch.zeros(3, 6, model.net.cfg.n_out, dtype=torch.float64)
    a0 = model.coefficients(zeros, bd, T, log_g)
    M = coefficient_map(model, bd, T, log_g, a0)
    c = torch.randn(3, 6, model.net.cfg.n_out, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    torch.testing.assert_close(a0 + c @ M, model.coefficients(c, bd, T, log_g), rtol=1e-12, atol=1e-10)
