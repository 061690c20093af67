"""What a first day with SE3Waypoints-v0 must not find: randomness that ignores the reset seed, valid
configs whose reset raises, silently ignored course keys or clamped twists, an unscaled time limit,
an uncapped reward term, and a Gymnasium checker that fails headless."""
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _env_helpers import tiny_checkpoint, tiny_generator  # noqa: E402

import quad_sim  # noqa: E402
from se3gym.envs.course import MAX_SEGMENT, MIN_ALTITUDE, Course, random_course  # noqa: E402
from se3gym.envs.waypoints import GENTLE, SE3WaypointsEnv, WaypointsConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
COURSE = {"start": {"position": [0.0, 0.0, 1.0]}, "waypoints": [{"position": [0.3, 0.1, 1.05], "yaw": 0.2}]}
NOISY = quad_sim.Disturbance(position_noise=0.004, velocity_noise=0.02, attitude_noise=0.01, rate_noise=0.05)


@pytest.fixture(scope="module")
def tiny():
    return tiny_generator()


def _first_reward(env, seed):
    env.reset(seed=seed, options={"course": COURSE})
    return env.step(np.zeros(env.action_space.shape, dtype=np.float32))[1]


def test_sensor_noise_follows_the_reset_seed(tiny):
    """The frozen-noise reproduction: one fixed course, noise on, zero action. Before, every seed gave
    the same reward (the simulator re-seeded from Disturbance.seed at each reset)."""
    env = SE3WaypointsEnv(generator=tiny, disturbance=NOISY, **GENTLE)
    r = {s: _first_reward(env, s) for s in (1, 2, 12345)}
    assert len(set(r.values())) == 3, r
    assert _first_reward(env, 2) == r[2]  # same seed, same episode
    other = SE3WaypointsEnv(generator=tiny, disturbance=NOISY, **GENTLE)
    assert _first_reward(other, 12345) == r[12345]
    quiet = SE3WaypointsEnv(generator=tiny, **GENTLE)  # without noise the seed does not matter on a fixed course
    assert _first_reward(quiet, 1) == _first_reward(quiet, 2)


def test_simulator_noise_from_a_given_generator():
    from quad_sim.reference import hover

    sim = quad_sim.Simulator(disturbance=NOISY)
    ref = hover((0.0, 0.0, 1.0), T=0.1)
    start = (np.array([0.0, 0.0, 1.0]), np.eye(3), np.zeros(3), np.zeros(3))

    def flown(rng):
        sim.reset(*start, rng=rng)
        return sim.fly(ref).position[-1]

    a, b = flown(np.random.default_rng(5)), flown(np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, flown(np.random.default_rng(6)))
    np.testing.assert_array_equal(flown(None), flown(None))  # Disturbance.seed: the same each reset
    with pytest.raises(ValueError, match="rng must be a numpy Generator"):
        sim.reset(*start, rng=5)


def test_bad_simulator_and_disturbance_input_is_named():
    sim = quad_sim.Simulator()
    with pytest.raises(ValueError, match="position is required"):
        sim.reset(None, np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="position must be finite"):
        sim.reset([0.0, np.nan, 1.0], np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"position must have shape \(3,\), got \(2,\)"):
        sim.reset([0.0, 1.0], np.eye(3), np.zeros(3), np.zeros(3))
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="Disturbance.seed must be an int >= 0"):
            quad_sim.Disturbance(seed=bad)


def test_random_courses_keep_their_altitude_range():
    """The altitude sweep: before, 294 of 300 16-waypoint courses in 1.0-1.2 m left the range."""
    for s in range(300):
        z = random_course(16, seed=s, start=(0.0, 0.0, 1.1), altitude=(1.0, 1.2)).positions[:, 2]
        assert z.min() >= 1.0 - 1e-12 and z.max() <= 1.2 + 1e-12, (s, z.min(), z.max())
    for s in range(200):
        c = random_course(16, seed=s, start=(0.0, 0.0, 0.3), altitude=(0.15, 0.5))
        pts = np.vstack([c.start_position, c.positions])
        legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        assert c.positions[:, 2].min() >= MIN_ALTITUDE and np.all((legs >= 0.35 - 1e-9) & (legs <= 0.6 + 1e-9))
    # the default setting draws what it drew before (legal courses are unchanged)
    c = random_course(4, seed=0)
    assert np.all((c.positions[:, 2] >= 0.6) & (c.positions[:, 2] <= 1.4))


def test_valid_configs_never_make_reset_raise(tiny):
    env = SE3WaypointsEnv(generator=tiny, altitude=(0.15, 0.5), start=(0.0, 0.0, 0.3), n_waypoints=3)
    for s in range(40):
        _, info = env.reset(seed=s)
        assert env.course.positions[:, 2].min() >= MIN_ALTITUDE and info["n_waypoints"] == 3


@pytest.mark.parametrize("kw, match", [
    (dict(start=(0.0, 0.0, 2.0)), "start altitude 2.000 m lies outside the altitude range"),
    (dict(altitude=(0.05, 1.0)), "below 0.15 m the vehicle touches the floor"),
    (dict(leg=(0.3, 1.0)), f"<= {MAX_SEGMENT} m"),
])
def test_configs_that_cannot_give_a_course_are_refused_up_front(kw, match):
    with pytest.raises(ValueError, match=match):
        WaypointsConfig(**kw)


def test_time_limit_scales_with_the_course(tiny):
    env = SE3WaypointsEnv(generator=tiny, max_steps_per_waypoint=1, n_waypoints=3)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    for k in range(1, 4):
        _, _, term, trunc, info = env.step(zero)
        assert info["max_steps"] == 3 and info["steps"] == k
        if term:
            break
        assert trunc == (k == 3)
    assert term or trunc
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(zero)
    env.reset(seed=0, options={"n_waypoints": 5})  # the limit follows the course length
    assert env._max_steps == 5
    assert WaypointsConfig().max_steps_per_waypoint * WaypointsConfig().n_waypoints == 64  # the old default
    with pytest.raises(ValueError, match="max_steps_per_waypoint"):
        WaypointsConfig(max_steps_per_waypoint=0)


def test_tracking_term_is_capped(tiny):
    env = SE3WaypointsEnv(generator=tiny, n_waypoints=1, **GENTLE)
    env.reset(seed=0)
    log = types.SimpleNamespace(duration=1.0, rms_position_error=2505.9, max_position_error=4000.0,
                                saturation_share=0.0)
    x = np.zeros(3)
    terms, _ = env._reward_terms(x, x, x, log, [], False, "divergence")
    assert terms["tracking"] == pytest.approx(-env.cfg.w_tracking * env.cfg.tracking_cap)
    log.rms_position_error = 0.01
    terms, _ = env._reward_terms(x, x, x, log, [], False, None)
    assert terms["tracking"] == pytest.approx(-env.cfg.w_tracking * 0.01)


@pytest.mark.parametrize("course, match", [
    ({"strat": {"position": [0, 0, 1]}, "waypoints": [{"position": [0.3, 0, 1]}]}, r"unknown keys \['strat'\]"),
    ({"start": {"positon": [0, 0, 1], "position": [0, 0, 1]}, "waypoints": [{"position": [0.3, 0, 1]}]},
     r"'start' has unknown keys \['positon'\]"),
    ({"waypoints": [{"position": [0.3, 0, 1], "yaww": 1.0}]}, r"waypoint 1 has unknown keys \['yaww'\]"),
])
def test_unknown_course_keys_are_refused_anywhere(course, match):
    with pytest.raises(ValueError, match=match):
        Course.from_dict(course)


def test_out_of_limit_twists_are_refused_and_clamps_reported(tiny):
    env = SE3WaypointsEnv(generator=tiny, n_waypoints=1, **GENTLE)
    fast = {"waypoints": [{"position": [0.3, 0.0, 1.0], "twist": [0, 0, 0, 5.0, 0, 0]}]}
    with pytest.raises(ValueError, match=r"waypoint 1: the linear part of its twist has norm 5 m/s, beyond"):
        env.reset(seed=0, options={"course": fast})
    spin = {"waypoints": [{"position": [0.3, 0.0, 1.0], "twist_dot": [0, 0, 50.0, 0, 0, 0]}]}
    with pytest.raises(ValueError, match="angular part of its twist_dot"):
        env.reset(seed=0, options={"course": spin})
    _, info = env.reset(seed=0, options={"course": COURSE})
    assert info["clamped_twist"] is False
    # a flown state beyond the limits: the proposal starts from it clamped, and says so
    g = env.course.start_pose()
    env.sim.reset(g[:3, 3], g[:3, :3], np.array([3.0, 0.0, 0.0]), np.zeros(3))
    env._proposal = env._drive(env._propose())
    info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))[4]
    assert info["clamped_twist"] is True


def test_plain_check_env_passes_headless(tmp_path):
    """Gymnasium's own checker with default arguments (it renders every declared mode right after a
    reset), in a process with no display and no MUJOCO_GL."""
    ckpt = tiny_checkpoint(tmp_path)
    code = ("import gymnasium, se3gym\nfrom gymnasium.utils.env_checker import check_env\n"
            f"env = gymnasium.make('SE3Waypoints-v0', generator={str(ckpt)!r}, n_waypoints=1, "
            f"render_size=(64, 48), rrd_path={str(tmp_path / 'r.rrd')!r})\n"
            "check_env(env.unwrapped)\nimport os\nprint('ok', os.environ.get('MUJOCO_GL'))")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300,
                         env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok egl")


def test_rerun_render_right_after_reset(tiny, tmp_path):
    from rerun.chunk import RrdReader

    env = SE3WaypointsEnv(generator=tiny, n_waypoints=2, render_mode="rerun", rrd_path=tmp_path / "a.rrd")
    with pytest.raises(RuntimeError, match="before reset"):
        env.render()
    env.reset(seed=0)
    path = env.render()
    assert path == tmp_path / "a.rrd" and sum(c.num_rows for c in RrdReader(path).stream().to_chunks()) > 0


def test_turbulence_and_randomization_follow_the_reset_seed(tiny):
    """Under the realistic preset every draw (turbulence, parameters, noise) comes from np_random."""
    env = SE3WaypointsEnv(generator=tiny, physics="realistic")
    r = {s: _first_reward(env, s) for s in (1, 2)}
    assert r[1] != r[2] and _first_reward(env, 1) == r[1]
    draws = []
    for s in (5, 5, 6):
        env.reset(seed=s, options={"course": COURSE})
        draws.append(env.sim.draw["mass"])
    assert draws[0] == draws[1] != draws[2]
    with pytest.raises(ValueError, match="physics must be one of"):
        WaypointsConfig(physics="stormy")


def test_rgb_frames_show_the_course_and_the_plan(tiny):
    """A frame shows the waypoints (orange spheres), the plan about to be flown (a blue tube) and a
    floor with a scale grid; skipped where MuJoCo can make no GL context."""
    env = SE3WaypointsEnv(generator=tiny, n_waypoints=3, render_mode="rgb_array", render_size=(240, 180))
    env.reset(seed=1)
    try:
        img = env.render().astype(int)
    except RuntimeError as exc:
        pytest.skip(f"no GL context for MuJoCo here: {exc}")
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    orange = (r > 180) & (g > 70) & (g < 190) & (b < 90)
    blue = (b > 150) & (r < 120)
    assert orange.sum() > 20 and blue.sum() > 10
    floor = img[img.shape[0] // 2:, :, 0]
    assert len(np.unique(floor // 8)) > 3  # the checker: more than one shade of grey
    bare = env.sim.render(240, 180)  # the same scene without the course
    assert not np.array_equal(bare, img.astype(np.uint8))
