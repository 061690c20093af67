"""The main job as a user runs it: the installed ``se3gym`` console script."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from se3gym.fly_cli import waypoints_reached

SCRIPT = Path(sys.executable).parent / "se3gym"


def _run(*args, cwd):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.run([str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True, timeout=300, env=env)


def _chunks(path):
    from rerun.chunk import RrdReader

    counts = {}
    for c in RrdReader(str(path)).stream().to_chunks():
        counts[c.entity_path] = counts.get(c.entity_path, 0) + c.num_rows
    return counts


@pytest.fixture(scope="module")
def untrained_checkpoint(tmp_path_factory):
    import torch

    from se3gym.generator import Generator

    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("ckpt") / "untrained.pt"
    Generator().save(p)
    return p


def test_help_lists_fly():
    out = subprocess.run([str(SCRIPT), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "fly" in out.stdout
    out = subprocess.run([str(SCRIPT), "fly", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--replan" in out.stdout and "--course" in out.stdout


def test_fly_on_shipped_defaults(tmp_path):
    """``se3gym fly --json`` with the shipped generator: all waypoints, no crash, a readable .rrd."""
    out = _run("fly", "--json", "--rrd", str(tmp_path / "flight.rrd"), cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("waypoints_reached", "rms_tracking_error", "max_tracking_error", "total_time",
                "plan_ms_per_segment", "crashed"):
        assert key in res
    assert res["waypoints_reached"] == res["waypoints"] == 6
    # the sprint regime, its model, its poly4d reference, thrust-aligned plans through tilted waypoints:
    # a racing course at quadrotor speed, not a crawl, flown with the attitude it was planned with
    assert not res["crashed"] and (res["regime"], res["agility"], res["checkpoint"]) == ("sprint", 4.2, "sprint")
    assert (res["align"], res["waypoint_attitude"], res["align_fallbacks"]) == (True, "thrust", 0)
    assert res["reference"] == "poly4d" and res["mean_speed"] > 1.5 and res["max_speed"] > 1.8
    assert 0 < res["rms_tracking_error"] <= res["max_tracking_error"] < 0.05
    assert res["attitude_error_deg"] < 8.0 and res["saturation_share"] < 0.02
    assert res["total_time"] > 0 and res["plan_ms_per_segment"] > 0
    assert f"wrote {tmp_path / 'flight.rrd'}" in out.stdout.splitlines()
    counts = _chunks(tmp_path / "flight.rrd")
    assert any("body" in e for e in counts) and sum(counts.values()) > 100


def test_fly_regimes_pick_their_models_and_references(tmp_path):
    """``--regime agile``: the 0.25 m unit and the agile model, segments flown as planned."""
    out = _run("fly", "--json", "--regime", "agile", "--waypoints", "2", "--no-rrd", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert (res["regime"], res["checkpoint"], res["reference"], res["length_unit"], res["agility"]) == \
        ("agile", "agile", "plan", 0.25, 3.5)
    assert res["waypoints_reached"] == 2 and "agile regime" in out.stdout


def test_fly_with_replanning_wind_and_png(tmp_path, untrained_checkpoint):
    out = _run("fly", "--json", "--checkpoint", str(untrained_checkpoint), "--replan", "--wind", "0.01", "0", "0",
               "--regime", "agile", "--agility", "1", "--waypoints", "3", "--seed", "5", "--rrd", str(tmp_path / "r.rrd"), "--png", str(tmp_path / "f.png"),
               cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["segments"] == 6 and res["replan"] == pytest.approx(0.3)
    assert res["waypoints_reached"] == 3 and not res["crashed"]
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert (tmp_path / "r.rrd").stat().st_size > 10_000


@pytest.mark.parametrize(
    "course, msg",
    [
        ("{oops", "not valid JSON"),
        ('{"waypoints": [{"position": [0.2, 0.0, 0.01]}]}', "unreachable"),
        ('{"waypoints": [{"position": [5.0, 0.0, 1.0]}]}', "unreachable in one segment"),
    ],
)
def test_bad_course_is_a_clear_error(tmp_path, untrained_checkpoint, course, msg):
    (tmp_path / "c.json").write_text(course)
    out = _run("fly", "--course", "c.json", "--checkpoint", str(untrained_checkpoint), "--no-rrd", cwd=tmp_path)
    assert out.returncode == 2
    assert msg in out.stderr and "Traceback" not in out.stderr


def test_fly_align_flies_the_planned_attitude(tmp_path):
    """Thrust-aligned plans (the sprint regime's default; ``--no-align``: the exact-pose refinement):
    the same course reaches every waypoint, every plan aligned, and the flown attitude follows the
    plan's several times closer than with the refined plans (the durations unchanged)."""
    runs = {}
    for flag in ((), ("--no-align",)):
        out = _run("fly", "--json", "--waypoints", "3", "--no-rrd", *flag, cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        runs[not flag] = json.loads(out.stdout.strip().splitlines()[-1])
    a, r = runs[True], runs[False]
    assert a["align"] and not r["align"] and a["align_fallbacks"] == 0 and a["waypoints_reached"] == 3
    assert r["refine_not_converged"] == 0  # every refined plan reached its pose tolerance
    assert a["attitude_error_deg"] < 0.6 * r["attitude_error_deg"], (a["attitude_error_deg"], r["attitude_error_deg"])
    assert a["total_time"] == pytest.approx(r["total_time"], rel=1e-6)  # (its float64 copy of the model)
    assert a["plan_terminal_error_max"] < 1e-5
    out = _run("fly", "--align", "--no-refine", "--no-rrd", cwd=tmp_path)
    assert out.returncode == 2 and "exclude each other" in out.stderr and "Traceback" not in out.stderr
    # --no-refine alone flies the raw plans: the regime's alignment does not apply to them
    out = _run("fly", "--json", "--no-refine", "--waypoints", "1", "--no-rrd", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    raw = json.loads(out.stdout.strip().splitlines()[-1])
    assert not raw["align"] and not raw["refine"] and raw["waypoint_attitude"] == "thrust"


def test_fly_level_waypoints(tmp_path):
    """``--waypoint-attitude level`` (the sprint regime passes them tilted into the turn by default):
    every waypoint reached, the plans land on the level goals."""
    out = _run("fly", "--json", "--waypoints", "3", "--no-rrd", "--waypoint-attitude", "level", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["waypoint_attitude"] == "level" and res["waypoints_reached"] == 3 and not res["crashed"]
    assert res["plan_terminal_error_max"] < 1e-5 and res["rms_tracking_error"] < 0.02


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    out = _run("fly", "--checkpoint", str(tmp_path / "none.pt"), "--no-rrd", cwd=tmp_path)
    assert out.returncode == 2
    assert "checkpoint not found" in out.stderr and "Traceback" not in out.stderr


def test_waypoints_reached_counts_in_order():
    goals = np.tile(np.eye(4), (3, 1, 1))
    goals[:, :3, 3] = [[1, 0, 0], [2, 0, 0], [3, 0, 0]]
    path = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2.5, 0, 0]], dtype=float)
    assert waypoints_reached(path, goals) == 2
    skip_first = np.array([[2, 0, 0], [3, 0, 0], [1, 0, 0]], dtype=float)
    assert waypoints_reached(skip_first, goals) == 1  # 2 and 3 before 1 do not count


def test_the_flight_picture_draws_planned_and_flown_body_frames():
    """The README picture's triads: at every one of n_frames instants three thin plan axes and three
    thick flown axes, each along its own rotation's columns (a plan yawed 90 deg from the flight
    shows its x axis along the flown y axis)."""
    import matplotlib.pyplot as plt

    import quad_sim
    from quad_sim.reference import figure_eight
    from se3gym.fly_cli import flight_figure

    log = quad_sim.fly(figure_eight(period=4.0, T=2.0), quad_sim.Quadrotor.crazyflie())
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    g = np.tile(np.eye(4), (len(log), 1, 1))
    g[:, :3, :3] = log.rotation @ Rz
    g[:, :3, 3] = log.position
    fig = flight_figure(log, g[-1:], plan_poses=(log.t, g), n_frames=4)
    try:
        ax = fig.axes[0]
        axes = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 2]
        thin = [ln for ln in axes if ln.get_linewidth() < 1.0]
        thick = [ln for ln in axes if ln.get_linewidth() > 1.0]
        assert len(thin) == len(thick) == 3 * 4
        def direction(ln):
            x, y, z = (np.asarray(v, dtype=float) for v in ln.get_data_3d())
            d = np.array([x[1] - x[0], y[1] - y[0], z[1] - z[0]])
            return d / np.linalg.norm(d)
        k = int(np.searchsorted(log.t, log.t[0]))
        np.testing.assert_allclose(direction(thick[0]), log.rotation[k][:, 0], atol=1e-9)  # flown x
        np.testing.assert_allclose(direction(thin[0]), log.rotation[k][:, 1], atol=1e-9)  # plan x = flown y
        assert "body frames" in ax.get_title() and len(fig.axes) == 3
    finally:
        plt.close(fig)
