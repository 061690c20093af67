"""The flown evaluation at an agility setting (finetune.agile): the measures are the flights'."""
import math

import numpy as np
import pytest

import quad_sim
from finetune.agile import fly_courses, sweep_markdown, sweep_plot
from se3gym.generator.model import Generator


@pytest.fixture(scope="module")
def shipped():
    from se3gym.paths import ASSETS

    return Generator.load(ASSETS / "generator_quad_stage2.pt").double()


def test_fly_courses_measures_the_flights(shipped):
    gentle, agile = fly_courses(shipped, 1.0, 3), fly_courses(shipped, 3.5, 3)
    for r in (gentle, agile):
        assert r["courses"] == 3 and len(r["courses_detail"]) == 3 and r["infeasible_plans"] == 0
        assert [c["waypoints"] for c in r["courses_detail"]] == [2, 3, 4]
        assert 0 <= r["crash_rate"] <= 1 and r["mean_speed_mean"] > 0
    # faster plans: shorter courses, faster flight, larger tracking and attitude errors
    assert agile["course_time_mean"] < gentle["course_time_mean"] / 2
    assert agile["mean_speed_mean"] > 2 * gentle["mean_speed_mean"]
    assert agile["rms_tracking_error_mean"] > gentle["rms_tracking_error_mean"]
    assert agile["attitude_error_deg_mean"] > gentle["attitude_error_deg_mean"]
    # one course by hand: the same plan flown alone gives the same tracking figures
    from se3gym.envs.course import random_course
    from se3gym.envs.synthesis import plan_course
    from se3gym.envs.units import PlanningUnits
    from finetune.agile import AGILE_SEED

    units = PlanningUnits.agile(3.5)
    quad = quad_sim.Quadrotor.crazyflie()
    plan = plan_course(random_course(2, seed=AGILE_SEED), lambda bd, W: shipped.plan(bd, W, refine=True, warn=False),
                       units.metric(quad.params.mass, quad.params.inertia), units, pass_speed=0.15 * 3.5)
    log = quad_sim.fly(plan.reference(dt=0.01), quad, rng=np.random.default_rng(AGILE_SEED))
    c0 = agile["courses_detail"][0]
    assert c0["rms_tracking_error"] == pytest.approx(log.rms_position_error, rel=1e-9)
    assert c0["course_time"] == pytest.approx(plan.total_time)


def test_sweep_table_and_plot(tmp_path):
    row = {"agility": 1.0, "mean_speed_mean": 0.2, "crash_rate": 0.0, "rms_tracking_error_mean": 1e-4,
           "max_tracking_error_max": 3e-4, "saturation_share_mean": 0.0, "align_deg_mean": 1.0,
           "attitude_error_deg_mean": 1.0, "course_time_mean": 10.0}
    sweep = {"a": [row, dict(row, agility=3.0, crash_rate=0.5)], "b": [row, dict(row, agility=3.0, rms_tracking_error_mean=math.nan)]}
    md = sweep_markdown(sweep)
    assert md.count("\n") == 5 and "| a | 3 |" in md
    png = sweep_plot(sweep, tmp_path / "s.png")
    assert open(png, "rb").read(4) == b"\x89PNG"
    with pytest.raises(ValueError, match="n_courses"):
        fly_courses(None, 1.0, 0)


def test_sprint_courses_fly_the_smoothed_reference_of_their_regime(shipped):
    """regime="sprint": long racing legs on the 0.5 m unit, flown as their poly4d fit and passed tilted
    into the turn by default; the figures are those of the smoothed flight of the same plan."""
    from finetune.agile import AGILE_SEED
    from se3gym.envs.synthesis import plan_course
    from se3gym.envs.units import regime

    r = fly_courses(shipped, 4.0, 2, regime="sprint", aligned=False)
    assert r["regime"] == "sprint" and r["smooth"] is True and r["infeasible_plans"] == 0
    assert r["waypoint_attitude"] == "thrust" and r["aligned"] is False
    d = fly_courses(shipped, 4.0, 1, regime="sprint")  # the regime's planning by default: thrust-aligned
    assert d["aligned"] is True and d["fallbacks"] == 0 and d["crash_rate"] == 0
    raw = fly_courses(shipped, 4.0, 2, regime="sprint", smooth=False, aligned=False)
    assert raw["smooth"] is False and raw["course_time_mean"] == pytest.approx(r["course_time_mean"])
    reg = regime("sprint")
    units, quad = reg.units(4.0), quad_sim.Quadrotor.crazyflie()
    plan = plan_course(reg.course(2, seed=AGILE_SEED), lambda bd, W: shipped.plan(bd, W, refine=True, warn=False),
                       units.metric(quad.params.mass, quad.params.inertia), units, pass_speed=reg.pass_speed_at(4.0),
                       waypoint_attitude="thrust")
    log = quad_sim.fly(plan.reference(dt=0.01, smooth=True), quad, rng=np.random.default_rng(AGILE_SEED))
    assert r["courses_detail"][0]["rms_tracking_error"] == pytest.approx(log.rms_position_error, rel=1e-9)
    level = fly_courses(shipped, 4.0, 2, regime="sprint", waypoint_attitude="level", aligned=False)
    assert level["waypoint_attitude"] == "level" and level["rms_tracking_error_mean"] != r["rms_tracking_error_mean"]
    assert np.linalg.norm(np.diff(log.position, axis=0), axis=1).sum() > 1.0  # a leg of 1-1.5 m


def test_same_speed_ratio_reads_the_pretrained_sweep_at_stage2s_speed():
    """The attitude-error target without the durations: stage 2 is compared with the pretrained model
    at stage 2's own mean speed, read off the pretrained sweep (linear between its points)."""
    from finetune.evaluate import at_speed, same_speed_targets

    pts = [{"mean_speed_mean": v, "attitude_error_deg_mean": e} for v, e in ((0.5, 2.0), (1.0, 10.0), (1.5, 20.0))]
    crashed = {"mean_speed_mean": math.nan, "attitude_error_deg_mean": math.nan}
    assert at_speed(pts + [crashed], 1.25) == pytest.approx(15.0)
    assert at_speed(list(reversed(pts)), 0.5) == pytest.approx(2.0)
    assert math.isnan(at_speed(pts, 1.6)) and math.isnan(at_speed([crashed], 1.0))
    res = {"stage2": {"mean_speed_mean": 1.25, "attitude_error_deg_mean": 5.0},
           "stage2, aligned": {"mean_speed_mean": 1.0, "attitude_error_deg_mean": 1.0},
           "pretrained": {"mean_speed_mean": 1.5, "attitude_error_deg_mean": 20.0}}
    t = same_speed_targets(res, {"pretrained": pts})
    # at one setting the refined stage 2 would be 4x (20 / 5); at its own speed the pretrained model has 15
    assert t["pretrained_attitude_error_at_same_speed"] == pytest.approx(15.0)
    assert t["attitude_error_ratio_same_speed"] == pytest.approx(3.0) and not t["attitude_error_5x_lower_same_speed"]
    assert t["aligned_attitude_error_ratio_same_speed"] == pytest.approx(10.0)
    assert t["aligned_attitude_error_5x_lower_same_speed"]
    assert same_speed_targets(res, {}) == {}
