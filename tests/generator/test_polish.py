"""Energy polish (refine="energy"): the least-squares form is the energy, its Jacobian is right, it
lowers J_s at fixed T with the pose and boundary data held, and an optimum is its fixed point."""
import pytest
import torch

from se3gym.generator.plan import _setup64
from se3gym.generator.polish import _residuals, polish_energy
from se3gym.solvers import optimize
from se3gym.trajectory import TwistPolynomial
from se3gym.trajectory.jets import gauss_legendre

from _gen_helpers import problems, tiny_model

F64 = torch.float64


@pytest.fixture(scope="module")
def model():
    return tiny_model(perturb=0.05)


def _setup(model, ps):
    bd = ps.boundary()
    with torch.no_grad():
        out = model.raw(bd, ps.W)
        return (bd,) + _setup64(model, out, bd)


def test_residual_form_is_the_energy_and_its_derivative_is_exact(model):
    ps = problems("WCB", "MM", 3, seed=4)
    bd, a0, M, c, T, g = _setup(model, ps)
    a = (a0 + c @ M).detach()
    nodes, w = gauss_legendre(3 * 12 + 1, F64)
    L = torch.linalg.cholesky(ps.W)
    R = _residuals(a, T, L, 3, nodes, w.sqrt())
    J = TwistPolynomial.from_normalized(a, T).energy(ps.W, 3)
    torch.testing.assert_close(R.square().sum(-1), J, rtol=1e-12, atol=0)
    # the gradient of |R|^2 (reverse mode through the jets) against a central difference
    da = torch.randn(a.shape, generator=torch.Generator().manual_seed(0), dtype=F64)
    x = a.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(_residuals(x, T, L, 3, nodes, w.sqrt()).square().sum(), x)
    h = 1e-6
    fd = (_residuals(a + h * da, T, L, 3, nodes, w.sqrt()).square().sum()
          - _residuals(a - h * da, T, L, 3, nodes, w.sqrt()).square().sum()) / (2 * h)
    assert float((grad * da).sum()) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.parametrize("family", ["WB", "WCB"])
def test_energy_refinement_lowers_the_energy_and_keeps_the_constraints(model, family):
    ps = problems(family, "RM", 4, seed=2)
    bd = ps.boundary()
    pose_only, info_p = model.plan(bd, ps.W, refine=True, return_info=True, warn=False)
    polished, info_e = model.plan(bd, ps.W, refine="energy", return_info=True, warn=False)
    assert info_e.polished and info_e.refined and not info_p.polished
    torch.testing.assert_close(polished.T, pose_only.T, rtol=0, atol=0)  # T is not changed
    assert bool(info_e.converged.all()) and float(info_e.pose_error.max()) <= 1e-10
    torch.testing.assert_close(info_e.raw_pose_error, info_p.raw_pose_error)  # the network's own error
    J_p, J_e = pose_only.energy(ps.W, 3), polished.energy(ps.W, 3)
    assert bool((J_e <= J_p * (1 + 1e-9)).all()) and float((J_e / J_p).mean()) < 0.9
    for order, end in ((0, "start"), (0, "end"), (1, "start"), (1, "end")):
        tau = torch.tensor([0.0 if end == "start" else 1.0], dtype=F64)
        torch.testing.assert_close(polished.twist(tau=tau, order=order)[:, 0], bd.derivative(order, end),
                                   rtol=1e-9, atol=1e-9)


def test_an_optimum_is_a_fixed_point(model):
    """From the reference optimizer's fixed-T, limit-free optimum the polish cannot lower J_3."""
    ps = problems("WH", "MM", 1, seed=7)
    bd, a0, M, c_net, T, g = _setup(model, ps)
    opt, rep = optimize(bd[0], ps.W[0], 3, float(T[0]), None, degree=12)
    assert rep.success
    # the optimum in the generator's coordinates: a = a0 + c M (M has full row rank)
    c = torch.linalg.lstsq(M.T, (opt.normalized - a0[0]).transpose(-1, -2)).solution.transpose(-1, -2)[None]
    torch.testing.assert_close(a0 + c @ M, opt.normalized[None], rtol=1e-10, atol=1e-9)
    res = polish_energy(a0, M, c, T, g, ps.W, 3, 128, iterations=4)
    assert float(res.energy[0]) >= rep.energy * (1 - 1e-6)
    assert float(res.energy[0]) <= rep.energy * (1 + 1e-6)


def test_bad_refine_arguments(model):
    ps = problems("W0", "RR", 2)
    with pytest.raises(ValueError, match="refine must be"):
        model.plan(ps.boundary(), ps.W, refine="quick")
    with pytest.raises(ValueError, match="polish_iterations"):
        model.plan(ps.boundary(), ps.W, refine="energy", polish_iterations=0)


@pytest.mark.parametrize("s", [1, 2, 3])
def test_residual_jacobian_is_exact(model, s):
    """The analytic Jacobian (Christoffel array) equals central differences of the jet residuals."""
    from se3gym.generator.polish import christoffel, residual_jacobian

    ps = problems("WCB", "MM", 2, seed=4)
    bd, a0, M, c, T, g = _setup(model, ps)
    nodes, w = gauss_legendre(s * 12 + 1, F64)
    L = torch.linalg.cholesky(ps.W)
    R, J = residual_jacobian(a0 + c @ M, T, L, s, M, nodes, w.sqrt(), christoffel(ps.W))
    torch.testing.assert_close(R, _residuals(a0 + c @ M, T, L, s, nodes, w.sqrt()), rtol=1e-12, atol=1e-12)
    nv, h = J.shape[-1], 1e-6
    basis = torch.eye(nv, dtype=F64).reshape(nv, 6, -1)
    fd = torch.stack([(_residuals(a0 + (c + h * e) @ M, T, L, s, nodes, w.sqrt())
                       - _residuals(a0 + (c - h * e) @ M, T, L, s, nodes, w.sqrt())) / (2 * h) for e in basis], -1)
    assert float((J - fd).abs().max()) <= 1e-7 * float(fd.abs().max())


def test_energy_refinement_in_float32(model):
    """float32 problems (the shipped model's dtype): a float32 metric cast to float64 is symmetric
    only to float32 rounding; the refinement must accept it and return float32 plans."""
    ps = problems("WC", "MM", 3, seed=5, dtype=torch.float32)
    poly, info = model.plan(ps.boundary(), ps.W, refine="energy", return_info=True, warn=False)
    assert poly.dtype == torch.float32 and bool(info.converged.all())


def test_optimal_refinement_moves_T_and_lowers_the_objective(model):
    """refine="optimal": J_3 + alpha_t T over coefficients and T; the plan and the proposal agree."""
    ps = problems("WCB", "MM", 4, seed=9)
    bd = ps.boundary()
    pose_only = model.plan(bd, ps.W, refine=True, warn=False)
    best, info = model.plan(bd, ps.W, refine="optimal", return_info=True, warn=False, alpha_t=50.0)
    obj = lambda p: p.energy(ps.W, 3) + 50.0 * p.T  # noqa: E731
    assert bool(info.converged.all()) and info.polished
    assert not torch.allclose(best.T, pose_only.T) and bool((best.T <= model.cfg.limits.T_max).all())
    assert float(obj(best).mean()) < 0.9 * float(obj(pose_only).mean())
    prop = model.propose(bd, ps.W, refine="optimal", warn=False, alpha_t=50.0)
    torch.testing.assert_close(prop.plan().normalized, best.normalized, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(prop.T, best.T, rtol=1e-12, atol=0)


def test_the_fitted_duration_form_is_the_completion(model):
    """The polish evaluates ``a0(T)`` through a Laurent form fitted once; it must equal the completion
    at any T in [T_EPS, T_max], for a subset of the problems too, and fall back where it does not fit."""
    from se3gym.generator.plan import _completion64, _laurent_in_T
    from se3gym.trajectory import T_EPS

    ps = problems("WCB", "MM", 5, seed=3)
    bd = ps.boundary()
    with torch.no_grad():
        out = model.raw(bd, ps.W)
    a0, a0_of, M, c, T, g = _completion64(model, out, bd, fit_T=True)
    assert a0_of.__name__ == "a0_fit"
    bd64 = bd
    for Tv in (torch.full((5,), T_EPS, dtype=F64), torch.linspace(0.05, 9.5, 5, dtype=F64)):
        exact = model.coefficients(torch.zeros_like(c), _rel64(bd64), Tv, out["log_g"].to(F64))
        assert float((a0_of(Tv) - exact).abs().max()) <= 1e-11 * max(1.0, float(exact.abs().max()))
    idx = torch.tensor([3, 1])
    torch.testing.assert_close(a0_of(T[idx], idx), a0[idx], rtol=1e-10, atol=1e-10)

    def not_laurent(Tv, idx=None):
        return torch.exp(Tv)[:, None, None] * torch.ones(Tv.shape[0], 6, 13, dtype=F64)  # idx: the batch rows

    assert _laurent_in_T(not_laurent, T, 3, 10.0) is not_laurent


def _rel64(bd):
    from se3gym.geometry import se3
    from se3gym.trajectory import Boundary

    g = se3.exp(se3.log(bd.relative().to(F64), check=False))
    return Boundary(torch.eye(4, dtype=F64).expand_as(g), g, *(getattr(bd, k).to(F64) for k in ("xi0", "xiT", "dxi0", "dxiT")))


@pytest.mark.parametrize("backend", ["torch", "compiled"])  # the torch loop's batch bookkeeping, and the kernel
def test_problems_that_stop_leave_the_batch_untouched(model, backend):
    """Problems that stop early leave the batch (only the active ones are computed): the result
    follows a permutation of the batch, and a stopped problem does not change with more budget.
    (Batches of different sizes round differently, and the polish amplifies rounding along the
    energy's flat directions, so batch-vs-alone is no exact test.)"""
    from se3gym.generator.data import ProblemSet

    from se3gym.trajectory import _kernels

    ps = ProblemSet.cat([problems("W0", "RR", 2, seed=11), problems("WB", "MM", 2, seed=11)])
    bd, a0, M, c, T, g = _setup(model, ps)
    kw = dict(rtol=1e-4)
    with _kernels.use_backend(backend):
        batched = polish_energy(a0, M, c, T, g, ps.W, 3, 64, iterations=40, **kw)
        its = batched.iterations
        assert int(its.min()) < int(its.max()) < 40  # they stop at different iterations, before the budget
        more = polish_energy(a0, M, c, T, g, ps.W, 3, 64, iterations=80, **kw)
        p = torch.tensor([2, 0, 3, 1])
        perm = polish_energy(a0[p], M, c[p], T[p], g[p], ps.W[p], 3, 64, iterations=40, **kw)
    torch.testing.assert_close(more.c, batched.c, rtol=0, atol=0)
    torch.testing.assert_close(perm.energy, batched.energy[p], rtol=1e-6, atol=0)
    assert perm.iterations.tolist() == its[p].tolist()


def test_the_polish_stops_once_converged_and_loses_little(model):
    ps = problems("WH", "RM", 3, seed=12)
    bd, a0, M, c, T, g = _setup(model, ps)
    full = polish_energy(a0, M, c, T, g, ps.W, 3, 64, iterations=80, rtol=0.0)
    early = polish_energy(a0, M, c, T, g, ps.W, 3, 64, iterations=80, rtol=1e-4)
    assert int(early.iterations.max()) < int(full.iterations.min())
    assert bool((early.energy <= full.energy * (1 + 5e-3)).all())
    assert bool((early.energy < early.initial_energy).all())


def test_optimal_refinement_of_the_shipped_model_reaches_the_optimizer():
    """The benchmark problem where 10 polish iterations stopped at 96x the free-T optimizer's
    objective (WB no. 12 of docs/results/methods.json before the iteration budget and the stopping
    rule): the default refinement must now come within 1.2x of it."""
    from se3gym.bench.methods import benchmark_problems
    from se3gym.generator import Generator

    gen = Generator.pretrained()
    ps = benchmark_problems("WB", 30, 0)
    bd, W = ps.boundary()[12:13], ps.W[12:13]
    poly = gen.plan(bd, W, refine="optimal", warn=False)
    ours = float(poly.energy(W, 3)[0] + 50.0 * poly.T[0])
    ref, rep = optimize(bd[0], W[0], 3, None, gen.cfg.limits, degree=12, max_iter=1000)
    assert rep.success
    assert ours <= 1.2 * (rep.energy + 50.0 * float(ref.T))


def test_the_budgeted_polish_comes_back_near_the_pose_constraint():
    """refine="fast" (the free-T polish on FAST_POLISH_ITERATIONS steps) on the same problem: its
    first steps leave the pose constraint by |r|_W^2 ~ 0.03-0.24 before coming back, and while an
    iterate had to be within 1e-2 to count, ten steps returned the network's plan (109x the
    optimum). Now the short polish lands within 1.2x of the converged one."""
    from se3gym.bench.methods import benchmark_problems
    from se3gym.generator import Generator
    from se3gym.generator.plan import FAST_POLISH_ITERATIONS

    gen = Generator.pretrained()
    ps = benchmark_problems("WB", 30, 0)
    bd, W = ps.boundary()[12:13], ps.W[12:13]

    def objective(poly):
        return float(poly.energy(W, 3)[0] + 50.0 * poly.T[0])

    raw = gen.plan(bd, W, warn=False)
    fast, info = gen.plan(bd, W, refine="fast", return_info=True, warn=False)
    same = gen.plan(bd, W, refine="optimal", polish_iterations=FAST_POLISH_ITERATIONS, warn=False)
    best = gen.plan(bd, W, refine="optimal", warn=False)
    assert info.polished and bool(info.converged.all())
    assert float(fast.T[0]) != float(raw.T[0])  # the duration is a variable
    torch.testing.assert_close(fast.normalized, same.normalized, rtol=0, atol=0)
    assert objective(fast) <= 1.2 * objective(best) and objective(fast) < 0.05 * objective(raw)


def test_the_limit_penalty_is_the_violation_and_its_jacobian_is_exact():
    """DynPenalty's squared residuals sum to w * Limits.violation on its grid, and its Jacobian in
    the head output is autograd's (where a bound is exceeded and where not)."""
    from se3gym.generator.polish import DynPenalty
    from se3gym.problem import Limits

    g = torch.Generator().manual_seed(5)
    lim, b, n1, nc = Limits(), 4, 13, 9
    a0 = 3.0 * torch.randn(b, 6, n1, generator=g, dtype=F64)
    Mc = torch.randn(nc, n1, generator=g, dtype=F64)
    c = torch.randn(b, 6, nc, generator=g, dtype=F64)
    T = 1.0 + torch.rand(b, generator=g, dtype=F64)
    w = 0.5 + torch.rand(b, generator=g, dtype=F64)
    pen = DynPenalty(lim, 3, n1, 100)
    a = a0 + c @ Mc
    R = pen.residuals(a, T, w)
    tau = torch.arange(1, 101, dtype=F64) / 100
    poly = TwistPolynomial.from_normalized(a, T)
    viol = lim.violation([poly.twist(tau=tau, order=i) for i in range(2)])
    assert float(viol.min()) > 0 and bool((R == 0).any())  # both sides of the kink are exercised
    torch.testing.assert_close(R.square().sum(-1), w * viol, rtol=1e-12, atol=0)
    R2, J = pen.jacobian(a, T, w, Mc)
    torch.testing.assert_close(R2, R, rtol=0, atol=0)
    Ja = torch.func.jacrev(lambda x: pen.residuals(a0 + x @ Mc, T, w))(c)  # (b, rows, b, 6, nc)
    Ja = torch.stack([Ja[i, :, i] for i in range(b)]).flatten(-2)
    torch.testing.assert_close(J, Ja, rtol=1e-12, atol=1e-14)


def test_refined_plans_respect_the_dynamic_limits():
    """refine="optimal" and "energy" keep the generator's dynamic limits (the penalty of the polish):
    on WCB benchmark problems the refined plans stay within them to ~1e-3 in c_dyn (the reference
    optimizer's own grid, 100 points), and on those where the unconstrained polish exceeds them most
    the penalty takes most of the excess away."""
    from se3gym.bench.methods import benchmark_problems
    from se3gym.generator import Generator

    gen = Generator.pretrained()
    ps = benchmark_problems("WCB", 30, 0)
    tau = torch.arange(1, 101, dtype=F64) / 100
    lim = gen.cfg.limits

    def c_dyn(poly):
        return lim.violation([poly.twist(tau=tau, order=i) for i in range(2)])

    with torch.no_grad():
        a0, M, c, T, g = _setup64(gen, gen.raw(ps.boundary(), ps.W), ps.boundary())
    raw = c_dyn(TwistPolynomial.from_normalized(a0 + c @ M, T))
    # without the penalty the same polish leaves the limits
    pol = polish_energy(a0, M, c, T, g, ps.W, 3, 64, iterations=60, rtol=1e-4)
    loose = c_dyn(TwistPolynomial.from_normalized(a0 + pol.c @ M, T))
    hard = torch.argsort(loose, descending=True)[:10]
    assert float(loose[hard].mean()) > 1e-3, loose
    for name, idx, bound in (("first ten", torch.arange(10), 1e-3), ("ten hardest", hard, None)):
        sub = ps[idx]
        for mode in ("optimal", "energy"):
            free, info = gen.plan(sub.boundary(), sub.W, refine=mode, warn=False, return_info=True)
            assert bool(info.converged.all())
            viol = float(c_dyn(free).mean())
            if bound is not None:  # within the limits, and no worse than the network's own plans
                assert viol <= bound and viol <= float(raw[idx].mean()) + 1e-3, (name, mode, viol)
            else:  # the penalty is what keeps them: the test would notice its loss
                assert viol < float(loose[idx].mean()) / 4, (name, mode, viol, float(loose[idx].mean()))
