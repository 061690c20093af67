"""Thrust-aligned planning (finetune.aligned): exact pose and boundary twists, the alignment gained,
the translation kept, the fallback, bad input, and the start attitude plan_course hands over."""
import numpy as np
import pytest
import torch

import quad_sim
from finetune.aligned import AlignConfig, AlignedPlanner
from finetune.penalties import QuadLimits, alignment_angle, quad_state
from se3gym.envs.synthesis import plan_course
from se3gym.envs.units import regime
from se3gym.generator import Generator
from se3gym.geometry import se3
from se3gym.paths import ASSETS


@pytest.fixture(scope="module")
def sprint():
    reg = regime("sprint")
    units = reg.units(4.0)
    quad = quad_sim.Quadrotor.crazyflie()
    gen = Generator.load(ASSETS / "generator_quad_sprint.pt").double()
    return reg, units, quad, gen, units.metric(quad.params.mass, quad.params.inertia)


def _segments(sprint, planner, waypoints=3, seed=91_003):
    """The (boundary, start attitude) of each segment of a sprint course as ``planner`` plans it."""
    reg, units, quad, gen, W = sprint
    seen = []

    class Recorder:
        needs_start_attitude = True

        def __call__(self, bd, W_, R0):
            seen.append((bd, W_, R0))
            return planner(bd, W_, R0)

    plan = plan_course(reg.course(waypoints, seed=seed), Recorder(), W, units, pass_speed=reg.pass_speed_at(4.0))
    return plan, seen


def _angle_deg(poly, R0, units, lim):
    return float(torch.rad2deg(alignment_angle(quad_state(units.poly_from_planning(poly), R0, lim, 64))).mean())


def test_aligned_plans_land_exactly_and_turn_to_the_thrust(sprint):
    reg, units, quad, gen, W = sprint
    aligned = AlignedPlanner(gen, quad.params, units)
    plan, seen = _segments(sprint, aligned)
    lim = QuadLimits.from_params(quad.params)
    assert aligned.planned == len(seen) == 3 and aligned.fallbacks == 0
    for bd, W_, R0 in seen:
        refined = gen.plan(bd, W_, refine=True, warn=False)
        poly = aligned(bd, W_, R0=R0)
        # the terminal pose exactly, the boundary twists exactly (the completion), the duration unchanged
        r = se3.log(se3.inverse(bd.gT) @ poly.end_pose(gen.cfg.n_steps), check=False)
        assert float(r.norm()) < 1e-8
        for order in (0, 1):
            torch.testing.assert_close(poly.twist(tau=torch.tensor([0.0, 1.0], dtype=torch.float64), order=order)[0],
                                       torch.stack((bd.derivative(order, "start")[0], bd.derivative(order, "end")[0])),
                                       rtol=0, atol=1e-9)
        torch.testing.assert_close(poly.T, refined.T, rtol=0, atol=0)
        # between the collocation points too (64 intervals here against its 32): the attitude follows
        # the thrust several times closer than the refined plan's
        before, after = _angle_deg(refined, R0, units, lim), _angle_deg(poly, R0, units, lim)
        assert after < 0.5 * before, (before, after)
        assert aligned.last[0]["align_deg_after"] < aligned.last[0]["align_deg_before"]
        # the translation stays the network's (within a few cm of a 1-1.5 m leg; the last segment's stop
        # is reshaped into a hover: within 10 cm)
        rest = not bool(bd.xiT.any() or bd.dxiT.any())
        dp = (poly.poses(32)[..., :3, 3] - refined.poses(32)[..., :3, 3]).norm(dim=-1).max() * units.length
        assert float(dp) < (0.10 if rest else 0.05), float(dp)
    assert rest  # (the course ends at rest: the last segment had the hover rows)
    assert plan.terminal_errors().max() < 1e-6


def test_the_default_steps_converge_where_the_former_damping_held_them_back(sprint):
    """8 steps at damping 1e-8 (the defaults) against the former 4 steps at 1e-6: the damping kept the
    steps near the refined plan in directions the residuals see weakly, and the plans ~2x further from
    the thrust (held-out sprint courses: 3.5 -> 1.7 deg plan alignment, 4.6 -> 3.2 deg attitude error)."""
    reg, units, quad, gen, W = sprint
    lim = QuadLimits.from_params(quad.params)
    assert AlignConfig().iterations == 8 and AlignConfig().eps == 1e-8
    now, former = AlignedPlanner(gen, quad.params, units), AlignedPlanner(gen, quad.params, units,
                                                                          AlignConfig(iterations=4, eps=1e-6))
    _, seen = _segments(sprint, now)
    a_now = [_angle_deg(now(bd, W_, R0=R0), R0, units, lim) for bd, W_, R0 in seen]
    a_former = [_angle_deg(former(bd, W_, R0=R0), R0, units, lim) for bd, W_, R0 in seen]
    assert now.fallbacks == former.fallbacks == 0
    assert np.mean(a_now) < 0.7 * np.mean(a_former), (a_now, a_former)
    assert all(n < f for n, f in zip(a_now, a_former)), (a_now, a_former)


def _end_jerk_snap(poly, units):
    """The world-frame jerk [m/s^3] and snap [m/s^4] at the end of a planning-unit plan, by a degree-6
    least-squares fit of its last positions (finite differences of the flown quantity, not the formula)."""
    si = units.poly_from_planning(poly)
    n = 4000
    p = si.poses(n)[0, -41:, :3, 3].numpy()
    T = float(si.T[0])
    t = np.linspace(T - 40 * T / n, T, 41) - T
    c = np.polynomial.polynomial.polyfit(t, p, 6)  # (7, 3): p(T + t) = sum_k c_k t^k
    return 6 * c[3], 24 * c[4]


def test_a_segment_ending_at_rest_ends_in_a_flat_hover(sprint):
    """At a rest end the aligned plan's translation has zero jerk and snap (the hover rows), so a
    quadrotor arriving there needs no body rate or angular acceleration; without the rows the plan
    stops with a large jerk (what saturated the rotors at the end of the sprint courses)."""
    reg, units, quad, gen, W = sprint
    _, seen = _segments(sprint, lambda bd, W_, R0: gen.plan(bd, W_, refine=True, warn=False), waypoints=2)
    bd, W_, R0 = seen[-1]
    assert not bool(bd.xiT.any() or bd.dxiT.any())
    hover = AlignedPlanner(gen, quad.params, units)(bd, W_, R0=R0)
    plain = AlignedPlanner(gen, quad.params, units, AlignConfig(hover_ends=False))(bd, W_, R0=R0)
    tau1 = torch.tensor([1.0], dtype=torch.float64)
    for order in (2, 3):  # the rows themselves: d^k v / dt^k at T
        assert float(hover.twist(tau=tau1, order=order)[0, 0, 3:].abs().max()) < 1e-7
    j, s = _end_jerk_snap(hover, units)
    j0, s0 = _end_jerk_snap(plain, units)
    assert np.abs(j).max() < 0.05 and np.abs(s).max() < 5.0, (j, s)  # m/s^3, m/s^4 (fit error)
    assert np.abs(j0).max() > 20.0, j0  # the plain plan's stop (~100 m/s^3)
    # a segment ending in motion gets no hover rows: the same plan either way
    bd1, W1, R1 = seen[0]
    torch.testing.assert_close(AlignedPlanner(gen, quad.params, units)(bd1, W1, R0=R1).normalized,
                               AlignedPlanner(gen, quad.params, units, AlignConfig(hover_ends=False))(bd1, W1, R0=R1).normalized,
                               rtol=0, atol=0)


def test_a_plan_that_does_not_improve_falls_back_to_the_refined_plan(sprint):
    reg, units, quad, gen, W = sprint
    stuck = AlignedPlanner(gen, quad.params, units, AlignConfig(iterations=0, land_iterations=0))
    _, seen = _segments(sprint, stuck, waypoints=2)
    assert stuck.fallbacks == stuck.planned == 2 and all(r["fallback"] for r in stuck.last)
    bd, W_, R0 = seen[0]
    torch.testing.assert_close(stuck(bd, W_, R0=R0).normalized, gen.plan(bd, W_, refine=True, warn=False).normalized,
                               rtol=0, atol=0)
    # aligned but not landed (no landing steps, a tolerance the KKT steps alone do not reach): refined plan
    unlanded = AlignedPlanner(gen, quad.params, units, AlignConfig(iterations=1, land_iterations=0, pose_tol=1e-14))
    torch.testing.assert_close(unlanded(bd, W_, R0=R0).normalized,
                               gen.plan(bd, W_, refine=True, warn=False).normalized, rtol=0, atol=0)
    assert unlanded.last[0]["fallback"] and unlanded.last[0]["pose_residual"] > 1e-14


def test_plan_course_hands_over_each_segments_start_attitude(sprint):
    reg, units, quad, gen, W = sprint
    plan, seen = _segments(sprint, lambda bd, W_, R0: gen.plan(bd, W_, refine=True, warn=False))
    course = reg.course(3, seed=91_003)
    np.testing.assert_allclose(seen[0][2][0].numpy(), course.start_pose()[:3, :3], atol=1e-12)
    for k in (1, 2):  # where the previous segment ended, as planned
        np.testing.assert_allclose(seen[k][2][0].numpy(), plan.segments[k - 1].end_pose()[:3, :3], atol=1e-9)
        np.testing.assert_allclose(plan.segments[k].g0[:3, :3], seen[k][2][0].numpy(), atol=0)


def test_bad_input_is_refused(sprint):
    reg, units, quad, gen, W = sprint
    aligned = AlignedPlanner(gen, quad.params, units)
    _, seen = _segments(sprint, lambda bd, W_, R0: gen.plan(bd, W_, refine=True, warn=False), waypoints=1)
    bd, W_, R0 = seen[0]
    with pytest.raises(ValueError, match="start attitudes R0"):
        aligned(bd, W_)
    with pytest.raises(ValueError, match="R0"):
        aligned(bd, W_, R0=torch.eye(4, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"R0 must be \(3, 3\) or \(1, 3, 3\)"):
        aligned(bd, W_, R0=torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    with pytest.raises(ValueError, match=r"\(B,\) batch"):
        aligned(bd[0], W_[0], R0=R0[0])
    for bad in (dict(w_position=-1.0), dict(points=0), dict(eps=0.0), dict(iterations=1.5)):
        with pytest.raises(ValueError, match="AlignConfig"):
            AlignConfig(**bad)
