"""Reference optimizer: known optima, optimality conditions, limits, bad input."""
import math

import pytest
import torch

from se3gym.geometry import geodesic, metrics, se3
from se3gym.solvers import Limits, SolveReport, optimize
from se3gym.trajectory import Boundary, TwistPolynomial, pose_error

F64 = torch.float64
EYE = torch.eye(4, dtype=F64)


def _perturbed(plan: TwistPolynomial, s: int, gen, scale: float) -> TwistPolynomial:
    """The plan with noise on its free coefficients (same boundary twist data): a warm start
    the optimizer has to walk back from."""
    a = plan.normalized.clone()
    a[..., 2 * (s - 1):] += scale * torch.randn(a[..., 2 * (s - 1):].shape, generator=gen, dtype=F64)
    return TwistPolynomial.from_normalized(a, plan.T)


def test_w0_pure_translation_is_the_euclidean_quintic(gen):
    a, b_w, T = 0.2, 1.7, 2.0
    W = metrics.W0(a, b_w, dtype=F64)
    d = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    g = EYE.clone()
    g[:3, 3] = d
    bnd = Boundary(EYE, g)
    # the pose equation holds for the Magnus-discretised end pose: fine steps make that the
    # continuous one to ~1e-10
    plan, rep = optimize(bnd, W, 3, T, degree=6, n_steps=256)
    assert rep.success, rep.reason
    # start the optimizer away from the optimum: it must come back
    start = _perturbed(plan, 3, gen, 0.3)
    plan, rep = optimize(bnd, W, 3, T, degree=6, n_steps=256, warm_start=start, tol=1e-13)
    assert rep.success, rep.reason
    J_exact = 720 * b_w * float(d @ d) / T ** 5
    assert rep.energy == pytest.approx(J_exact, rel=1e-7)
    t = torch.linspace(0, T, 21, dtype=F64)
    xi = plan.twist(t)
    assert float(xi[:, :3].abs().max()) < 1e-6  # no rotation
    u = t / T
    v_quintic = (30 * u ** 2 * (1 - u) ** 2 / T)[:, None] * d
    torch.testing.assert_close(xi[:, 3:], v_quintic, rtol=0, atol=1e-5)
    assert rep.pose_error < 1e-20


@pytest.mark.parametrize("family", ["WH", "WC"])
def test_s1_is_the_geodesic(family, gen):
    W = metrics.sample(family, 1, generator=gen, dtype=F64)[0]
    xi0 = torch.tensor([0.6, -0.3, 0.4, 0.8, 0.2, -0.5], dtype=F64)
    T = 1.5
    g_T, xi_T = geodesic(W, xi0, T, steps=256)
    bnd = Boundary(EYE, g_T)
    plan, rep = optimize(bnd, W, 1, T, degree=8, n_steps=64)
    assert rep.success, rep.reason
    zero, end = torch.zeros(1, dtype=F64), torch.full((1,), T, dtype=F64)
    torch.testing.assert_close(plan.twist(zero)[0], xi0, rtol=0, atol=2e-4)
    torch.testing.assert_close(plan.twist(end)[0], xi_T, rtol=0, atol=2e-4)
    # constant speed: J_1 = T |xi0|_W^2
    assert rep.energy == pytest.approx(T * float(xi0 @ W @ xi0), rel=1e-6)
    # and the geodesic from the plan's initial twist reaches the goal
    g_hat, _ = geodesic(W, plan.twist(zero)[0], T, steps=256)
    assert float(se3.log(se3.inverse(g_T) @ g_hat).norm()) < 1e-3


def _el_interior(plan: TwistPolynomial, W) -> float:
    tau = torch.linspace(0.05, 0.95, 50, dtype=F64)
    E = plan.el_residual(W, 3, tau=tau)
    return float(((E @ W) * E).sum(-1).mean().sqrt())


def test_el_residual_small_at_the_optimum(gen):
    """A polynomial cannot make E_3 vanish, but at the optimum it shrinks with the degree and is
    far below that of a non-optimal plan with the same boundary data and end pose."""
    W = metrics.sample("WH", 1, generator=gen, dtype=F64)[0]
    g = se3.exp(torch.tensor([0.9, -0.4, 0.3, 1.0, 0.5, -0.4], dtype=F64))
    xi0 = torch.tensor([0.3, 0.2, -0.1, 0.3, 0.0, 0.2], dtype=F64)
    bnd = Boundary(EYE, g, xi0=xi0)
    low, rep_low = optimize(bnd, W, 3, 2.5, degree=8, n_steps=64, tol=1e-12)
    plan, rep = optimize(bnd, W, 3, 2.5, degree=12, n_steps=64, tol=1e-12)
    assert rep.success and rep_low.success, (rep.reason, rep_low.reason)
    assert rep.energy <= rep_low.energy
    assert _el_interior(plan, W) < 0.2 * _el_interior(low, W)
    # a non-optimal plan: perturbed free coefficients, end pose restored (one iteration)
    other, rep_o = optimize(bnd, W, 3, 2.5, degree=12, n_steps=64, warm_start=_perturbed(plan, 3, gen, 0.1),
                            max_iter=1)
    assert rep_o.pose_error < 1e-12
    assert rep_o.energy > rep.energy * 1.05
    assert _el_interior(plan, W) < 0.2 * _el_interior(other, W)


def test_free_T_is_stationary_in_T():
    W = metrics.W0(0.1, 1.0, dtype=F64)
    g = se3.exp(torch.tensor([0.5, 0.0, -0.3, 1.2, 0.4, 0.0], dtype=F64))
    bnd = Boundary(EYE, g)
    alpha = 20.0
    plan, rep = optimize(bnd, W, 3, None, alpha_t=alpha, degree=7, n_steps=32)
    assert rep.success, rep.reason
    F_star = rep.energy + alpha * rep.T
    for f in (0.93, 1.07):
        _, rep_f = optimize(bnd, W, 3, rep.T * f, degree=7, n_steps=32)
        assert rep_f.success
        assert rep_f.energy + alpha * rep_f.T > F_star * (1 + 1e-4)
    # the translation part alone has its optimum at T^6 = 5 * 720 b |d|^2 / alpha (no rotation coupling for W0)


def test_limits_are_respected_when_active():
    W = metrics.W0(0.05, 1.0, dtype=F64)
    g = EYE.clone()
    g[:3, 3] = torch.tensor([2.0, 0.0, 0.0], dtype=F64)
    bnd = Boundary(EYE, g)
    T = 2.0
    free_plan, _ = optimize(bnd, W, 3, T, degree=8, n_steps=32)
    peak = float(free_plan.twist(torch.linspace(0, T, 201, dtype=F64))[:, 3:].norm(dim=-1).max())
    assert peak == pytest.approx(15 / 8 * 2.0 / T, rel=1e-3)
    lim = Limits(v_max=0.9 * peak, dv_max=100.0, omega_max=10.0, domega_max=100.0)
    plan, rep = optimize(bnd, W, 3, T, lim, degree=8, n_steps=32, n_points=40)
    assert rep.success, rep.reason
    speeds = plan.twist(torch.arange(1, 40, dtype=F64) / 40 * T)[:, 3:].norm(dim=-1)
    assert float(speeds.max()) <= lim.v_max * (1 + 1e-6)
    assert float(speeds.max()) > 0.99 * lim.v_max  # the bound is active
    assert rep.energy > 720 * 4.0 / T ** 5  # costs more than the unconstrained quintic
    assert rep.dyn_violation < 1e-10  # measured on the same grid


def test_infeasible_limits_are_reported_not_hidden():
    W = metrics.W0(0.05, 1.0, dtype=F64)
    g = EYE.clone()
    g[:3, 3] = torch.tensor([3.0, 0.0, 0.0], dtype=F64)
    lim = Limits(v_max=0.5)  # 3 m in 1 s needs more than 3 m/s
    plan, rep = optimize(Boundary(EYE, g), W, 3, 1.0, lim, degree=6, n_steps=32, max_iter=10)
    assert not rep.success
    assert "dynamic limits exceeded" in rep.reason and rep.dyn_violation > 1.0
    assert isinstance(plan, TwistPolynomial)


def test_report_figures_match_the_plan_and_batches(gen):
    W = metrics.sample("WC", 2, generator=gen, dtype=F64)
    g = se3.exp(torch.tensor([[0.4, 0.1, -0.2, 0.6, 0.2, 0.1], [-0.3, 0.5, 0.2, -0.4, 0.3, 0.5]], dtype=F64))
    bnd = Boundary(EYE.expand(2, 4, 4), g)
    plans, reps = optimize(bnd, W, 3, torch.tensor([1.5, 2.0], dtype=F64), degree=6, n_steps=32)
    assert plans.shape == (2,) and len(reps) == 2 and all(isinstance(r, SolveReport) for r in reps)
    for i in range(2):
        assert reps[i].success, reps[i].reason
        assert reps[i].T == pytest.approx([1.5, 2.0][i])
        assert reps[i].energy == pytest.approx(float(plans[i].energy(W[i], 3)), rel=1e-12)
        pe = float(pose_error(plans[i].end_pose(32), g[i], W[i]))
        assert reps[i].pose_error == pytest.approx(pe, abs=1e-20)
        assert reps[i].pose_error <= 1e-8
    # float32 in, float32 plan out (solved in float64)
    p32, r32 = optimize(bnd[0].to(torch.float32), W[0].float(), 3, 1.5, degree=6, n_steps=32)
    assert p32.dtype == torch.float32 and r32.success
    torch.testing.assert_close(p32.normalized.double(), plans[0].normalized, rtol=0, atol=1e-4)


def test_bad_input():
    W = metrics.W0(0.1, 1.0, dtype=F64)
    g = se3.exp(torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0], dtype=F64))
    bnd = Boundary(EYE, g)
    with pytest.raises(ValueError, match="T must be"):
        optimize(bnd, W, 3, 0.0)
    with pytest.raises(ValueError, match="T must be"):
        optimize(bnd, W, 3, -1.0)
    with pytest.raises(ValueError, match="exceeds T_max"):
        optimize(bnd, W, 3, 12.0)
    with pytest.raises(ValueError, match="T_max"):
        Limits(T_max=0.0)
    with pytest.raises(ValueError, match="omega_max"):
        Limits(omega_max=math.inf)
    with pytest.raises(ValueError, match="exceeds the limits"):
        fast = Boundary(EYE, g, xi0=torch.tensor([0.0, 0, 0, 5.0, 0, 0], dtype=F64))
        optimize(fast, W, 3, 2.0, Limits(v_max=2.0))
    with pytest.raises(ValueError, match="alpha_t"):
        optimize(bnd, W, 3, None, alpha_t=0.0)
    with pytest.raises(ValueError, match="degree"):
        optimize(bnd, W, 3, 2.0, degree=3)
    with pytest.raises(ValueError, match="s must be"):
        optimize(bnd, W, 4, 2.0)
    with pytest.raises(ValueError, match="boundary"):
        optimize("not a boundary", W, 3, 2.0)
    with pytest.raises(ValueError, match="W"):
        optimize(bnd, torch.eye(5, dtype=F64), 3, 2.0)
    with pytest.raises(ValueError, match="warm_start"):
        optimize(bnd, W, 3, 2.0, warm_start="plan")


@pytest.mark.slow
def test_benchmark_sample_all_families_and_phases():
    """One sampled problem per (family, phase), free T, default limits: all solved to 1e-8."""
    from se3gym.generator.data import FAMILIES, PHASES, DataConfig, sample_problems

    cfg = DataConfig(reverse_pairs=False, perturbed_copies=0)
    for f, fam in enumerate(FAMILIES):
        for p, ph in enumerate(PHASES):
            ps = sample_problems(fam, ph, 1, cfg, generator=torch.Generator().manual_seed(100 * f + p))
            plan, rep = optimize(ps.boundary()[0], ps.W[0], 3, None, cfg.limits)
            assert rep.success, (fam, ph, rep.reason)
            assert rep.pose_error <= 1e-8 and rep.dyn_violation < 1e-9
            assert 0 < rep.T <= cfg.limits.T_max


def test_free_T_never_exceeds_T_max():
    """With a negligible time weight the optimum sits on the T_max bound; the returned plan's T must
    be <= T_max exactly (the bound on the scaled variable once mapped back to 10.000000000000002)."""
    from se3gym.solvers import Limits

    lim = Limits(T_max=3.0)
    g = se3.exp(torch.tensor([0.4, -0.2, 0.1, 0.6, 0.2, -0.3], dtype=F64))
    plan, rep = optimize(Boundary(EYE, g), metrics.W0(1.0, 2.0, dtype=F64), 3, None, lim, alpha_t=1e-6, degree=8)
    assert float(plan.T) <= lim.T_max and rep.T <= lim.T_max
    assert rep.T == pytest.approx(lim.T_max, rel=1e-6)
