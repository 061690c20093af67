"""Flight regimes (se3gym.envs.units.REGIMES): planning units, courses and legs per regime."""
import math

import numpy as np
import pytest
import torch

from se3gym.envs.course import MAX_LEG, WAYPOINT_ATTITUDES, Course, check_twist_limits, max_segment, random_course
from se3gym.envs.synthesis import plan_course
from se3gym.envs.units import QUAD_LENGTH_UNIT, REGIMES, PlanningUnits, regime
from se3gym.envs.waypoints import WaypointsConfig
from se3gym.problem import Limits


def _azimuth_turns(course: Course) -> np.ndarray:
    d = np.diff(np.vstack([course.start_position[None], course.positions]), axis=0)[:, :2]
    az = np.arctan2(d[:, 1], d[:, 0])
    return np.abs((np.diff(az) + math.pi) % (2 * math.pi) - math.pi)


def test_max_bend_bounds_the_turn_from_leg_to_leg():
    bend = math.radians(60.0)
    turns = np.concatenate([_azimuth_turns(random_course(8, seed=s, leg=(1.0, 1.5), length_unit=0.5,
                                                         max_bend=bend)) for s in range(40)])
    assert turns.max() <= bend + 1e-9
    assert turns.max() > 0.8 * bend  # the bound is used, not a narrower one
    free = np.concatenate([_azimuth_turns(random_course(8, seed=s)) for s in range(40)])
    assert free.max() > math.radians(150.0)  # without it, near reversals occur
    with pytest.raises(ValueError, match="max_bend"):
        random_course(3, max_bend=4.0)


def test_leg_limits_follow_the_length_unit():
    assert max_segment() == 3 * QUAD_LENGTH_UNIT and max_segment(0.5) == MAX_LEG == 1.5
    with pytest.raises(ValueError, match="0.75 m"):
        random_course(3, leg=(1.0, 1.5))
    c = random_course(3, seed=2, leg=(1.0, 1.5), length_unit=0.5)
    assert np.all((c.legs() >= 1.0 - 1e-9) & (c.legs() <= 1.5 + 1e-9))
    # a course with a 1.2 m leg is a course; planning it with the 0.25 m unit is refused, naming the way out
    far = Course.from_dict({"waypoints": [{"position": [1.2, 0.0, 1.0]}]})
    planner = lambda bd, W: None  # noqa: E731 (never reached)
    with pytest.raises(ValueError, match=r"more than 0.75 m.*--regime sprint"):
        plan_course(far, planner, PlanningUnits().metric(0.044, (3e-5, 3e-5, 6e-5)), PlanningUnits())
    with pytest.raises(ValueError, match="more than 0.75 m"):
        check_twist_limits(far, Limits(), PlanningUnits())
    check_twist_limits(far, Limits(), PlanningUnits(length=0.5))
    with pytest.raises(ValueError, match="more than 1.5 m"):
        Course.from_dict({"waypoints": [{"position": [1.6, 0.0, 1.0]}]})


def test_regimes_pose_their_flights():
    agile, sprint, gentle = regime("agile"), regime("sprint"), regime("gentle")
    # agile: the courses and pass speeds the agile evaluation always flew (0.15 m/s x agility)
    for a in (1.0, 3.5, 5.0):
        assert agile.pass_speed_at(a) == pytest.approx(0.15 * a)
        assert agile.units(a) == PlanningUnits.agile(a)
    assert gentle.units() == PlanningUnits() and gentle.checkpoint == "stage2"
    assert sprint.units().length == 0.5 and sprint.units().agility == 4.2
    # sprint at 4.2: the planning-unit pass speed of the models' first evaluation (1.6 m/s at agility 4)
    assert sprint.pass_speed_at(4.0) == pytest.approx(1.6) and sprint.pass_speed_at() == pytest.approx(1.68)
    assert (sprint.waypoint_attitude, sprint.align) == ("thrust", True)
    assert all((r.waypoint_attitude, r.align) == ("level", False) for r in (agile, gentle))
    # every regime's legs fit its length unit, and its pass speed is inside the generator's limits
    for r in REGIMES.values():
        assert r.leg[1] <= max_segment(r.length_unit)
        u = r.units()
        v = u.twist_to_planning(torch.tensor([0.0, 0, 0, r.pass_speed, 0, 0], dtype=torch.float64))
        assert float(v[3]) <= Limits().bounds(0)[1]
        cfg = WaypointsConfig(**{k: v for k, v in r.env_config().items() if k != "generator"})
        assert cfg.length_unit == r.length_unit and cfg.max_bend == r.max_bend
        course = r.course(4, seed=1)
        check_twist_limits(course, Limits(), u)
        assert r.waypoint_attitude in WAYPOINT_ATTITUDES and isinstance(r.align, bool)
    with pytest.raises(ValueError, match="known: gentle, agile, sprint"):
        regime("fast")


def test_twist_limit_errors_name_both_values_in_si_at_the_agility():
    """A given waypoint twist beyond the generator's limit at the setting: the error gives both in SI
    (the bound by the units' own conversion: 0.5 m/s x length unit / time unit)."""
    lim = Limits()
    u = PlanningUnits.agile(4.2, 0.5)
    b_lin, b_ang = lim.bounds(0)[1] * 0.5 * 4.2, lim.bounds(0)[0] * 4.2  # 4.2 m/s and 12.6 rad/s
    ok = Course.from_dict({"waypoints": [{"position": [1.0, 0.0, 1.0], "twist": [0, 0, 0, 0.95 * b_lin, 0, 0]}]})
    check_twist_limits(ok, lim, u)
    fast = Course.from_dict({"waypoints": [{"position": [1.0, 0.0, 1.0], "twist": [0, 0, 0, 5.0, 0, 0]}]})
    with pytest.raises(ValueError, match=rf"linear part of its twist has norm 5 m/s, beyond the generator's limit {b_lin:.4g} m/s"):
        check_twist_limits(fast, lim, u)
    spin = Course.from_dict({"waypoints": [{"position": [1.0, 0.0, 1.0], "twist": [0, 0, 13.0, 0, 0, 0]}]})
    with pytest.raises(ValueError, match=rf"angular part of its twist has norm 13 rad/s, beyond the generator's limit {b_ang:.4g} rad/s"):
        check_twist_limits(spin, lim, u)


@pytest.fixture(scope="module")
def sprint_plan():
    from se3gym.generator import Generator
    from se3gym.paths import ASSETS

    gen = Generator.load(ASSETS / "generator.pt").double().eval()
    r = regime("sprint")
    u = r.units()
    W = u.metric(0.044, (3.3e-5, 3.6e-5, 5.9e-5))
    return plan_course(r.course(4, seed=3), lambda bd, W_: gen.plan(bd, W_, refine=True, warn=False), W, u,
                       pass_speed=r.pass_speed)


def test_smoothed_reference_removes_the_jerk_steps_and_keeps_the_plan(sprint_plan):
    raw, smooth = sprint_plan.reference(0.01), sprint_plan.reference(0.01, smooth=True)
    assert smooth.t[0] == raw.t[0] and smooth.t[-1] == pytest.approx(raw.t[-1])
    x = np.stack([np.interp(raw.t, smooth.t, smooth.x[:, i]) for i in range(3)], 1)
    assert np.abs(x - raw.x).max() < 2e-3  # within 2 mm of the plan
    np.testing.assert_allclose(smooth.x[-1], raw.x[-1], atol=1e-9)  # exact at the end


    def step(ref):  # [m/s^3]: the largest change of jerk between samples that its snap does not explain
        dt = np.diff(ref.t)[:, None]
        return np.linalg.norm(np.diff(ref.x_dddot, axis=0) - 0.5 * (ref.x_ddddot[1:] + ref.x_ddddot[:-1]) * dt,
                              axis=1).max()

    assert step(raw) > 10.0  # where segments meet
    assert step(smooth) < 0.02 * step(raw)


def test_the_env_takes_a_regime():
    import gymnasium

    import se3gym  # noqa: F401 (registers the env)

    cfg = regime("sprint").env_config()
    env = gymnasium.make("SE3Waypoints-v0", physics="ideal", n_waypoints=2, **cfg)
    obs, _ = env.reset(seed=4)
    course = env.unwrapped.course
    assert np.all((course.legs() >= 1.0 - 1e-9) & (course.legs() <= 1.5 + 1e-9))
    assert _azimuth_turns(course).max() <= math.pi / 3 + 1e-9
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert np.isfinite(info["segment_time"]) and env.unwrapped.units.length == 0.5
    env.close()


def test_cli_names_and_defaults_follow_the_regimes(capsys):
    import json

    from se3gym.cli import main
    from se3gym.envs.synthesis import SMOOTH_PIECE
    from se3gym.export_cli import build_parser as export_parser
    from se3gym.fly_cli import DEFAULT_REGIME, REGIME_NAMES

    assert REGIME_NAMES == tuple(REGIMES) and DEFAULT_REGIME in REGIMES
    import argparse

    p = argparse.ArgumentParser()
    export_parser(p)
    assert p.parse_args([]).max_piece == SMOOTH_PIECE  # an export is the upload `fly --reference poly4d` flies
    # --agility alone keeps the meaning it had before the regimes: the agile regime's courses
    assert main(["fly", "--agility", "1", "--waypoints", "1", "--no-rrd", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (res["regime"], res["length_unit"], res["checkpoint"], res["reference"]) == ("agile", 0.25, "stage2", "plan")
