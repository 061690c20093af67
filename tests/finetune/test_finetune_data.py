"""Stage-1 data: flat-output sampling, SE(3) boundary reconstruction, feasibility, phases."""

import numpy as np
import pytest
import torch

from _finetune_helpers import params
from finetune.data import QuadDataConfig, _end_data, _poly_jets, _sample_curves, _states, sample_quad_problems
from finetune.penalties import QuadLimits
from se3gym.envs.units import PlanningUnits
from se3gym.problem import Limits


def test_shapes_phases_metric_and_limits(dtype):
    qp = sample_quad_problems(30, params(), seed=3, dtype=dtype)
    ps = qp.problems
    assert len(qp) == 30 and ps.g.dtype == dtype and qp.R0.shape == (30, 3, 3)
    assert ps.phase.bincount().tolist() == [10, 10, 10]
    p = params()
    W = PlanningUnits().metric(p.mass, p.inertia, dtype=dtype)
    torch.testing.assert_close(ps.W, W.expand(30, 6, 6))
    Limits().check_boundary(ps.boundary(), 3)  # raises if outside the generator's limits
    rest = lambda *x: torch.stack([v.abs().amax(-1) for v in x]).amax(0) == 0  # noqa: E731
    start_rest, end_rest = rest(ps.xi0, ps.dxi0), rest(ps.xiT, ps.dxiT)
    rr, rm, mm = (ps.phase == i for i in range(3))
    assert bool((start_rest & end_rest)[rr].all())
    assert bool((start_rest ^ end_rest)[rm].all())
    assert not bool((start_rest | end_rest)[mm].any())
    # a start at rest is level: the body z axis is world z
    torch.testing.assert_close(qp.R0[start_rest][:, :, 2], torch.tensor([0.0, 0, 1], dtype=dtype).expand(int(start_rest.sum()), 3))
    # seeded: float32 is float64 rounded
    q64 = sample_quad_problems(30, params(), seed=3, dtype=torch.float64)
    torch.testing.assert_close(ps.g, q64.problems.g.to(dtype))


def test_hermite_curves_hit_their_end_jets():
    rng = np.random.default_rng(0)
    cfg = QuadDataConfig()
    T, b, c, _, _ = _sample_curves(50, "RR", cfg, rng)
    jets = _poly_jets(b, T, np.array([0.0, 1.0]), 5)
    for k in range(1, 5):  # every derivative vanishes at both ends of a rest-to-rest curve
        assert np.abs(jets[k]).max() < 1e-9
    assert np.abs(jets[0][:, 0]).max() < 1e-12 and np.linalg.norm(jets[0][:, 1], axis=-1).max() <= cfg.displacement


def test_twist_derivative_is_derivative_of_body_twist():
    """xi_dot = (Omega_dot, R^T a - Omega x v) equals the finite difference of xi = (Omega, R^T x_dot)."""
    rng = np.random.default_rng(1)
    T, b, c, _, _ = _sample_curves(20, "MM", QuadDataConfig(), rng)
    p, ell, u0, h = params(), 0.25, 0.37, 1e-5

    from se3gym.envs.units import PlanningUnits

    def ends(u, time=1.0):
        st, x, _ = _states(T, b, c, np.array([u, 1.0]), p.mass, p.inertia)
        return _end_data(st, x, PlanningUnits(length=ell, time=time))

    lo, mid, hi = ends(u0 - h), ends(u0), ends(u0 + h)
    fd = (hi["xi0"] - lo["xi0"]) / (2 * h * T[:, None])
    np.testing.assert_allclose(mid["dxi0"], fd, rtol=1e-6, atol=1e-6)
    # and the relative pose: translation R0^T (x(1) - x(u0)) / ell
    st, x, _ = _states(T, b, c, np.array([u0, 1.0]), p.mass, p.inertia)
    d = np.einsum("nji,nj->ni", st.R[:, 0], x[0][:, 1] - x[0][:, 0]) / ell
    np.testing.assert_allclose(mid["g"][:, :3, 3], d, atol=1e-12)
    np.testing.assert_allclose(mid["g"][:, :3, :3], np.swapaxes(st.R[:, 0], -1, -2) @ st.R[:, 1], atol=1e-12)
    # with a time unit tau0 the twist scales by tau0, its derivative by tau0^2 (the pose not at all)
    fast = ends(u0, time=0.5)
    np.testing.assert_allclose(fast["xi0"], 0.5 * mid["xi0"], rtol=1e-12)
    np.testing.assert_allclose(fast["dxi0"], 0.25 * mid["dxi0"], rtol=1e-12)
    np.testing.assert_allclose(fast["g"], mid["g"], rtol=0, atol=0)


def test_curves_are_feasible_along_the_way():
    cfg = QuadDataConfig(check_points=17)
    lim = QuadLimits.from_params(params(), tilt_max_deg=5.0)
    qp = sample_quad_problems(24, params(), cfg, seed=5, limits=lim)
    assert len(qp) == 24
    tilt = torch.rad2deg(torch.acos(qp.R0[:, 2, 2].clamp(max=1.0)))
    assert float(tilt.max()) <= 5.0 + 1e-9


def test_infeasible_ranges_raise():
    cfg = QuadDataConfig(T_range=(0.2, 0.2), displacement=0.75)
    with pytest.raises(ValueError, match="feasible"):
        sample_quad_problems(4, params(), cfg, seed=0, max_rounds=2)
    with pytest.raises(ValueError, match="T_range"):
        QuadDataConfig(T_range=(2.0, 1.0))
    with pytest.raises(ValueError, match="phases"):
        QuadDataConfig(phases=("XX",))
    with pytest.raises(ValueError, match="n must"):
        sample_quad_problems(0, params())


def test_the_config_sets_the_filter_limits_and_the_agile_config_draws_at_its_envelope():
    """The shipped agile configs: planning time unit 1/3.5 s, the gentle ranges scaled by the
    agility, and the filter's rate and tilt bounds from [data] (with the gentle 3 rad/s and 30 deg
    the agile ranges cannot be drawn; with the config's 12 rad/s and 60 deg they can, and the
    starts tilt beyond 30 deg)."""
    import dataclasses

    from finetune.stage1 import load_stage1
    from finetune.stage2 import load_stage2

    s1 = load_stage1("assets/configs/finetune_stage1_agile.toml")
    s2 = load_stage2("assets/configs/finetune_stage2_agile.toml")
    cfg = s1.data
    assert cfg == s2.data and cfg.units.agility == pytest.approx(3.5)
    assert (cfg.omega_max, cfg.tilt_max_deg) == (s2.quad.omega_max, s2.quad.tilt_max_deg) == (12.0, 60.0)
    gentle = QuadDataConfig()
    assert cfg.v_max == pytest.approx(3.5 * gentle.v_max) and cfg.a_max == pytest.approx(3.5 ** 2 * gentle.a_max)
    qp = sample_quad_problems(48, params(), cfg, seed=3)
    tilt = torch.rad2deg(torch.acos(qp.R0[:, 2, 2].clamp(max=1.0)))
    assert float(tilt.max()) <= 60.0 + 1e-9 and float(tilt.max()) > 30.0
    with pytest.raises(ValueError, match="feasible"):
        sample_quad_problems(48, params(), dataclasses.replace(cfg, omega_max=3.0, tilt_max_deg=30.0), seed=3,
                             max_rounds=5)
    with pytest.raises(ValueError, match="tilt_max_deg"):
        QuadDataConfig(tilt_max_deg=0.0)
