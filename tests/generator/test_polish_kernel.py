"""The compiled energy polish (se3gym.generator._polish_kernel) against the torch reference: the same
iterates to rounding for every order, fixed and free T, with and without the limit penalty, and
the phases of one call equal to the polishes one after another."""
import pytest
import torch

from se3gym.generator.plan import _completion64
from se3gym.generator.polish import polish_energy, polish_phases
from se3gym.trajectory import TwistPolynomial, _kernels

from _gen_helpers import problems, tiny_model

F64 = torch.float64
pytestmark = pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba missing: only the torch path runs")


@pytest.fixture(scope="module")
def model():
    return tiny_model(perturb=0.05)


def _setup(model, ps, fit_T=False):
    bd = ps.boundary()
    with torch.no_grad():
        out = model.raw(bd, ps.W)
        return _completion64(model, out, bd, fit_T=fit_T)


def _both(fn):
    with _kernels.use_backend("torch"):
        ref = fn()
    with _kernels.use_backend("compiled"):
        got = fn()
    return ref, got


def _objective(model, a0_of, M, c, T, W, alpha_t=0.0):
    a = a0_of(T) + c @ M
    return TwistPolynomial.from_normalized(a, T).energy(W, model.cfg.s) + alpha_t * T


@pytest.mark.parametrize("family", ["W0", "WB", "WCB"])
@pytest.mark.parametrize("limited", [False, True])
def test_fixed_T_polish_matches_the_torch_reference(model, family, limited):
    ps = problems(family, "RM", 4, seed=5)
    a0, _, M, c, T, g = _setup(model, ps)
    lim = model.cfg.limits if limited else None
    ref, got = _both(lambda: polish_energy(a0, M, c, T, g, ps.W, 3, 64, iterations=8, limits=lim))
    torch.testing.assert_close(got.initial_energy, ref.initial_energy, rtol=1e-10, atol=0)
    # 1e-4: the torch reference itself moves by ~2e-5 between a batch and a problem alone while the
    # energy still falls 70x in 8 steps (rounding is amplified along the energy's flat directions)
    torch.testing.assert_close(got.energy, ref.energy, rtol=1e-4, atol=0)
    # (the coefficients themselves may differ along the energy's flat directions, where the polish
    # amplifies rounding: tests/generator/test_polish.py; the objective they reach may not)
    plain = _objective(model, lambda Tv: a0, M, got.c, T, ps.W)
    if limited:  # the reported objective adds the limit excess to the plan's energy
        assert bool((got.energy >= plain * (1 - 1e-9)).all())
    else:
        torch.testing.assert_close(got.energy, plain, rtol=1e-9, atol=0)
    assert got.iterations.tolist() == ref.iterations.tolist()
    torch.testing.assert_close(got.T, T)
    assert bool((got.energy < got.initial_energy).all())  # it polished


@pytest.mark.parametrize("limited", [False, True])
def test_free_T_polish_matches_the_torch_reference(model, limited):
    ps = problems("WCB", "MM", 4, seed=7)
    a0, a0_of, M, c, T, g = _setup(model, ps, fit_T=True)
    assert hasattr(a0_of, "laurent")  # the compiled path evaluates the Laurent form
    lim = model.cfg.limits if limited else None
    kw = dict(iterations=8, a0_of_T=a0_of, alpha_t=50.0, T_bounds=(0.05, 10.0), limits=lim, rtol=1e-4)
    ref, got = _both(lambda: polish_energy(a0, M, c, T, g, ps.W, 3, 64, **kw))
    torch.testing.assert_close(got.T, ref.T, rtol=1e-5, atol=0)
    torch.testing.assert_close(got.energy, ref.energy, rtol=1e-4, atol=0)
    assert got.iterations.tolist() == ref.iterations.tolist()
    assert not torch.equal(got.T, T)  # T moved
    # the reported objective is the plan's (energy + alpha_t T, plus the limit excess when limited)
    plain = _objective(model, a0_of, M, got.c, got.T, ps.W, 50.0)
    if limited:
        assert bool((got.energy >= plain * (1 - 1e-9)).all())
    else:
        torch.testing.assert_close(got.energy, plain, rtol=1e-9, atol=0)


@pytest.mark.parametrize("s", [1, 2])
def test_lower_orders_match_the_torch_reference(s):
    m = tiny_model(perturb=0.05, s=s, degree=8)
    ps = problems("WCB", "RM", 3, seed=9)
    a0, _, M, c, T, g = _setup(m, ps)
    ref, got = _both(lambda: polish_energy(a0, M, c, T, g, ps.W, s, 64, iterations=6, limits=m.cfg.limits))
    torch.testing.assert_close(got.initial_energy, ref.initial_energy, rtol=1e-10, atol=0)
    torch.testing.assert_close(got.energy, ref.energy, rtol=1e-4, atol=0)
    assert got.iterations.tolist() == ref.iterations.tolist()


def test_phases_equal_the_polishes_one_after_another(model):
    ps = problems("WB", "RM", 3, seed=3)
    a0, a0_of, M, c, T, g = _setup(model, ps, fit_T=True)
    kw = dict(iterations=6, a0_of_T=a0_of, alpha_t=50.0, rtol=1e-4)
    for backend in ("torch", "compiled"):
        with _kernels.use_backend(backend):
            both = polish_phases(a0, M, c, T, g, ps.W, 3, 64, (None, model.cfg.limits), **kw)
            first = polish_energy(a0, M, c, T, g, ps.W, 3, 64, **kw)
            a1 = a0_of.exact(first.T)
            second = polish_energy(a1, M, first.c, first.T, g, ps.W, 3, 64, limits=model.cfg.limits, **kw)
        torch.testing.assert_close(both.c, second.c, rtol=0, atol=0)
        torch.testing.assert_close(both.T, second.T, rtol=0, atol=0)
        assert both.iterations.tolist() == (first.iterations + second.iterations).tolist()
        torch.testing.assert_close(both.initial_energy, first.initial_energy, rtol=1e-12, atol=0)
        # the start's pose error, as the pose refinement measures it (the goal re-orthonormalised)
        from se3gym.geometry import se3
        from se3gym.trajectory import pose_error

        g_ro = se3.exp(se3.log(g, check=False))
        start = TwistPolynomial.from_normalized(a0 + c @ M, T).end_pose(64)
        torch.testing.assert_close(both.initial_pose_error, pose_error(start, g_ro, ps.W), rtol=1e-8, atol=1e-15)


def test_per_phase_budgets(model):
    ps = problems("WCB", "RM", 3, seed=8)
    a0, a0_of, M, c, T, g = _setup(model, ps, fit_T=True)
    kw = dict(a0_of_T=a0_of, alpha_t=50.0)
    for backend in ("torch", "compiled"):
        with _kernels.use_backend(backend):
            split = polish_phases(a0, M, c, T, g, ps.W, 3, 64, (None, model.cfg.limits), iterations=(3, 1), **kw)
            first = polish_energy(a0, M, c, T, g, ps.W, 3, 64, iterations=3, **kw)
            only = polish_phases(a0, M, c, T, g, ps.W, 3, 64, (None, model.cfg.limits), iterations=(3, 0), **kw)
        assert bool((split.iterations <= 4).all()) and bool((split.iterations > first.iterations).any())
        torch.testing.assert_close(only.c, first.c, rtol=0, atol=0)  # a zero budget leaves the phase out
        torch.testing.assert_close(only.T, first.T, rtol=0, atol=0)


def test_phases_refuse_bad_input(model):
    ps = problems("W0", "RR", 2, seed=1)
    a0, _, M, c, T, g = _setup(model, ps)
    with pytest.raises(ValueError, match="at least one phase"):
        polish_phases(a0, M, c, T, g, ps.W, 3, 64, ())
    other = type(model.cfg.limits)(omega_max=1.0)
    with pytest.raises(ValueError, match="same limits"):
        polish_phases(a0, M, c, T, g, ps.W, 3, 64, (model.cfg.limits, other))
    with pytest.raises(ValueError, match="dyn_weight"):
        polish_phases(a0, M, c, T, g, ps.W, 3, 64, (model.cfg.limits,), dyn_weight=-1.0)
    with pytest.raises(ValueError, match="one per phase"):
        polish_phases(a0, M, c, T, g, ps.W, 3, 64, (None, model.cfg.limits), iterations=(3,))
    with pytest.raises(ValueError, match="one per phase"):
        polish_phases(a0, M, c, T, g, ps.W, 3, 64, (None,), iterations=-1)
    for backend in ("torch", "compiled"):  # mismatched batches are refused, not read past (the kernel trusts shapes)
        with _kernels.use_backend(backend):
            with pytest.raises(ValueError, match=r"W must have shape \(2, 6, 6\)"):
                polish_energy(a0, M, c, T, g, ps.W[:1], 3, 64)
            with pytest.raises(ValueError, match="c0 must have shape"):
                polish_energy(a0, M, c[..., :-1], T, g, ps.W, 3, 64)


def test_fast_plans_match_across_backends():
    """What users call: refine="fast" of the shipped model, compiled (default) against torch, on
    benchmark problems of the stiff families."""
    from se3gym.bench.methods import benchmark_problems
    from se3gym.generator import Generator

    gen = Generator.pretrained()
    for family in ("WB", "WCB"):
        ps = benchmark_problems(family, 30, 0)[:4]
        bd, W = ps.boundary(), ps.W
        ref, got = _both(lambda: gen.plan(bd, W, refine="fast", warn=False, return_info=True))
        obj = [p.energy(W, 3) + 50.0 * p.T for p, _ in (ref, got)]
        torch.testing.assert_close(obj[1], obj[0], rtol=1e-5, atol=0)
        assert bool(got[1].converged.all())
        torch.testing.assert_close(got[1].raw_pose_error, ref[1].raw_pose_error, rtol=1e-9, atol=1e-15)
