"""SE3Waypoints-v0: checkers, determinism, reward bookkeeping, zero residual = generator plan, bad input,
crashes, vector envs, registration, render modes. A tiny untrained generator stands in for the
trained one (degree 6: action dim 19)."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _env_helpers import tiny_checkpoint, tiny_generator  # noqa: E402

from quad_sim.flatness import reference_from_twist  # noqa: E402
from se3gym.envs.course import random_course  # noqa: E402
from se3gym.envs.waypoints import GENTLE, REWARD_TERMS, SE3WaypointsEnv, WaypointsConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny():
    return tiny_generator()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("gen"))


def make(tiny, **kw):
    """The gentle task (ideal world, agility 1): these tests check the env's mechanics exactly."""
    kw = {"n_waypoints": 2, **GENTLE, **kw}
    return SE3WaypointsEnv(generator=tiny, **kw)


def test_gymnasium_and_sb3_check_env(tiny):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(make(tiny), skip_render_check=True)
    sb3_check_env(make(tiny), warn=True)


def test_seeded_envs_agree_exactly(tiny):
    a, b = make(tiny), make(tiny)
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    np.testing.assert_array_equal(oa, ob)
    assert not np.array_equal(oa, a.reset(seed=8)[0])
    a.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(3):
        act = rng.uniform(-0.3, 0.3, a.action_space.shape).astype(np.float32)
        ra, rb = a.step(act), b.step(act)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1:4] == rb[1:4]
        assert ra[4]["reward_terms"] == rb[4]["reward_terms"]
        if ra[2]:
            break


def test_reward_is_sum_of_terms_and_obs_in_space(tiny):
    env = make(tiny, n_waypoints=3)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    rng = np.random.default_rng(1)
    for _ in range(4):
        obs, r, term, trunc, info = env.step(rng.uniform(-0.2, 0.2, env.action_space.shape).astype(np.float32))
        assert env.observation_space.contains(obs)
        assert set(info["reward_terms"]) == set(REWARD_TERMS)
        assert r == pytest.approx(sum(info["reward_terms"].values()), abs=1e-12)
        f = info["feasibility"]
        assert set(f) == {"thrust_axis_alignment", "tilt", "thrust_margin", "moment_margin", "max_rate"}
        assert 0 <= f["tilt"] < 1.0 and f["thrust_margin"] > 0 and f["moment_margin"] > 0
        if term:
            break


def test_zero_action_flies_the_generator_plan_exactly(tiny):
    env = make(tiny)
    env.reset(seed=5)
    bd, W = env._proposal.boundary, env.W
    expected = tiny.plan(bd, W)[0]  # Generator.plan, refine=False
    torch.testing.assert_close(env._proposal.plan()[0].normalized, expected.normalized, rtol=0, atol=0)
    g0 = env._pose()
    ref = reference_from_twist(env.units.poly_from_planning(expected), g0, env.cfg.plan_dt)
    env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    log = env._logs[-1]
    grid = ref.resample(ref.t[0] + env.cfg.dt_control * np.arange(len(log)))
    np.testing.assert_array_equal(log.ref_position, grid.x)
    # a nonzero residual changes the plan
    assert not torch.equal(env._proposal.plan(torch.full((6, env.n_out), 0.1))[0].normalized,
                           env._proposal.plan()[0].normalized)


def test_refined_proposal_matches_generator_plan(tiny):
    env = make(tiny, refine=True)
    env.reset(seed=2)
    expected = tiny.plan(env._proposal.boundary, env.W, refine=True)[0]
    torch.testing.assert_close(env._proposal.plan()[0].normalized, expected.normalized, rtol=0, atol=0)


@pytest.mark.parametrize("bad, msg", [
    (np.full(19, np.nan), "NaN"),
    (np.full(19, 1.5), "out of range"),
    (np.zeros(18), "shape"),
])
def test_bad_actions(tiny, bad, msg):
    env = make(tiny)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=msg):
        env.step(bad)


@pytest.mark.parametrize("options, msg", [
    ({"coarse": 1}, "unknown reset options"),
    ({"n_waypoints": 0}, "n_waypoints"),
    ({"n_waypoints": "3"}, "n_waypoints"),
    ({"course": {"waypoints": []}}, "waypoints"),
    ({"course": {"waypoints": [{"position": [0.2, 0.0, 0.01]}]}}, "altitude"),
    ({"course": {"waypoints": [{"position": [5.0, 0.0, 1.0]}]}}, "unreachable"),
    ({"course": 3}, "Course"),
    ("nope", "dict"),
])
def test_malformed_options(tiny, options, msg):
    with pytest.raises(ValueError, match=msg):
        make(tiny).reset(seed=0, options=options)


def test_bad_config():
    with pytest.raises(ValueError, match="reach_radius"):
        WaypointsConfig(reach_radius=-1.0)
    with pytest.raises(ValueError, match="unknown SE3Waypoints options"):
        SE3WaypointsEnv(generator=tiny_generator(), nonsense=1)
    with pytest.raises(FileNotFoundError, match="not found"):
        SE3WaypointsEnv(generator="/nonexistent/gen.pt")


def test_fixed_course_and_k(tiny):
    env = make(tiny)
    course = random_course(3, seed=11)
    obs, info = env.reset(seed=0, options={"course": course.to_dict()})
    np.testing.assert_array_equal(env.course.positions, course.positions)
    _, info = env.reset(seed=0, options={"n_waypoints": 5})
    assert info["n_waypoints"] == 5


def test_huge_residual_crashes_cleanly(tiny):
    env = make(tiny, residual_scale_c=40.0, residual_scale_tau=3.0)
    env.reset(seed=1)
    obs, r, term, trunc, info = env.step(np.ones(env.action_space.shape, dtype=np.float32))
    assert term and info["crashed"] and info["crash_reason"]
    assert info["reward_terms"]["crash"] == -env.cfg.w_crash
    assert env.observation_space.contains(obs)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))


def test_replanning_runs_and_completes(tiny):
    env = make(tiny, n_waypoints=1, replan_fraction=0.4)
    env.reset(seed=4)
    for _ in range(10):
        _, _, term, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        if term:
            break
    assert info["is_success"] and not info["crashed"]


def test_gymnasium_vector_env(ckpt):
    import gymnasium

    import se3gym  # noqa: F401

    envs = gymnasium.make_vec("SE3Waypoints-v0", num_envs=2, vectorization_mode="sync",
                              generator=str(ckpt), n_waypoints=2)
    obs, _ = envs.reset(seed=[0, 1])
    assert obs.shape == (2, envs.single_observation_space.shape[0])
    obs, r, term, trunc, info = envs.step(np.zeros((2,) + envs.single_action_space.shape, dtype=np.float32))
    assert r.shape == (2,) and np.all(np.isfinite(r))
    envs.close()


def test_sb3_subproc_vec_env(ckpt):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = make_vec_env("se3gym:SE3Waypoints-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv,
                        env_kwargs={"generator": str(ckpt), "n_waypoints": 2})
    try:
        obs = venv.reset()
        for _ in range(2):
            obs, r, done, info = venv.step(np.zeros((2,) + venv.action_space.shape, dtype=np.float32))
        assert obs.shape[0] == 2 and np.all(np.isfinite(r))
    finally:
        venv.close()


def test_registered_on_import_gymnasium_first(ckpt):
    """``import gymnasium`` before ``import se3gym`` (the other order runs in the rgb_array test)."""
    code = ("import gymnasium\nimport se3gym\n"
            f"env = gymnasium.make('SE3Waypoints-v0', generator={str(ckpt)!r}, n_waypoints=1)\n"
            "env.reset(seed=0)\nassert env.spec.max_episode_steps is None\nprint('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


def test_rerun_render_mode_writes_rrd(tiny, tmp_path):
    from rerun.chunk import RrdReader

    path = tmp_path / "ep.rrd"
    env = make(tiny, n_waypoints=1, render_mode="rerun", rrd_path=path)
    env.reset(seed=0)
    env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert env.render() == path and path.stat().st_size > 0
    chunks = list(RrdReader(path).stream().to_chunks())
    assert sum(c.num_rows for c in chunks) > 0


def test_rgb_array_render_and_registration_se3gym_first(ckpt):
    """In a fresh process: ``import se3gym`` before gymnasium registers the env; rgb_array frames (skip
    when MuJoCo can make no GL context here)."""
    code = ("import numpy as np, se3gym, gymnasium\n"
            f"env = gymnasium.make('SE3Waypoints-v0', generator={str(ckpt)!r}, render_mode='rgb_array', "
            "render_size=(64, 48))\nassert env.spec.max_episode_steps is None\n"
            "env.reset(seed=0)\ntry:\n    img = env.render()\nexcept RuntimeError as e:\n    print('NOGL', e); raise SystemExit(0)\n"
            "assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 0\nprint('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120,
                         env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    assert out.returncode == 0, out.stderr
    if "NOGL" in out.stdout:
        pytest.skip("no GL context for MuJoCo here: " + out.stdout)
    assert out.stdout.strip().endswith("ok")


def test_bench_env_reports_steps_per_second(ckpt, tmp_path, capsys):
    import json

    from se3gym.cli import main

    assert main(["bench", "env", "--generator", str(ckpt), "--steps", "3", "--num-envs", "3", "--vector-steps", "2",
                 "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "env.json").read_text())
    assert r["steps"] == 3 and r["steps_per_s"] > 0 and r["sim_s_per_wall_s"] > 0
    assert set(r["tasks"]) == {"gentle", "agile"} and r["tasks"]["gentle"]["config"]["physics"] == "ideal"
    for task in r["tasks"].values():
        v = task["vector"]
        assert v["num_envs"] == 3 and v["segments"] == 6 and v["steps_per_s"] > 0
        assert v["ratio_to_single"] == pytest.approx(v["steps_per_s"] / task["single"]["steps_per_s"])
    md = (tmp_path / "env.md").read_text()
    assert "segments/s" in md and "| agile | vector | 3 |" in md


def test_plan_reaches_a_pure_translation_waypoint_in_one_segment(tiny):
    """Rest to rest, no rotation: the generator's prior is the exact quintic in planning units, so the
    plan ends at the waypoint in SI (a wrong unit conversion misses by a factor ell) and the flight
    reaches it in one step."""
    env = make(tiny)
    course = {"start": {"position": [0.0, 0.0, 1.0]}, "waypoints": [{"position": [0.4, -0.2, 1.1], "yaw": 0.0}]}
    env.reset(seed=0, options={"course": course})
    poly = env.units.poly_from_planning(env._proposal.plan()[0])
    end = env._pose() @ poly.end_pose(256).numpy()
    np.testing.assert_allclose(end[:3, 3], [0.4, -0.2, 1.1], atol=0.02)
    _, _, term, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert term and info["is_success"] and info["distance_to_target"] < env.cfg.reach_radius
