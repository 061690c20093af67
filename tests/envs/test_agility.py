"""Agility: SI flights posed to the generator through the planning time unit fly faster and still
reach their waypoints (se3gym fly and the env)."""
import json

import numpy as np
import pytest

from se3gym.cli import main


def _fly(capsys, *extra):
    assert main(["fly", "--regime", "agile", "--waypoints", "3", "--seed", "1", "--no-rrd", "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_agile_flight_reaches_its_waypoints_faster(capsys):
    # one model at both settings (the regime's own choice switches models at agility 2), so the
    # planning-unit plans are the same and only the time unit changes
    slow, fast = (_fly(capsys, "--checkpoint", "agile", "--agility", a) for a in ("1", "2.5"))
    assert slow["waypoints_reached"] == fast["waypoints_reached"] == 3 and not fast["crashed"]
    assert fast["total_time"] == pytest.approx(slow["total_time"] / 2.5, rel=0.05)  # durations / agility
    assert fast["mean_speed"] == pytest.approx(2.5 * slow["mean_speed"], rel=0.1)  # speeds x agility
    assert fast["refine_not_converged"] == 0 and fast["agility"] == 2.5
    with pytest.raises(SystemExit):
        main(["fly", "--agility", "fast"])


def test_env_agility_scales_the_segments():
    from se3gym.envs.waypoints import SE3WaypointsEnv

    course = {"waypoints": [{"position": [0.4, 0.0, 1.1], "yaw": 0.3}]}
    times = {}
    for a in (1.0, 2.0):
        env = SE3WaypointsEnv(generator="stage2", agility=a)
        env.reset(seed=0, options={"course": course})
        _, _, term, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        assert term and info["is_success"]
        times[a] = info["segment_time"]
    assert times[2.0] == pytest.approx(times[1.0] / 2, rel=0.05)


def test_planned_vs_flown_attitude_and_the_planned_frame_in_the_replay(tmp_path, capsys):
    from rerun.chunk import RrdReader

    res = _fly(capsys, "--agility", "1")
    assert 0 < res["attitude_error_deg"] <= res["attitude_error_max_deg"] < 5.0
    assert main(["fly", "--waypoints", "1", "--rrd", str(tmp_path / "f.rrd")]) == 0
    ents = {c.entity_path for c in RrdReader(str(tmp_path / "f.rrd")).stream().to_chunks()}
    assert {"/world/plan", "/world/plan/axes", "/world/quad/axes"} <= ents


def test_attitude_error_is_the_angle_to_the_interpolated_plan():
    import quad_sim
    from quad_sim.reference import figure_eight
    from quad_sim.so3np import exp

    log = quad_sim.fly(figure_eight(T=2.0))
    np.testing.assert_allclose(log.planned_vs_flown_attitude(log.t, log.rotation), 0.0, atol=1e-7)
    off = exp(np.array([0.0, 0.0, 0.1]))
    np.testing.assert_allclose(log.planned_vs_flown_attitude(log.t[::5], log.rotation[::5] @ off), 0.1, atol=2e-3)
    with pytest.raises(ValueError, match="t_plan"):
        log.planned_vs_flown_attitude(log.t[:1], log.rotation[:1])
