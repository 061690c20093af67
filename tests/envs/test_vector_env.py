"""SE3WaypointsVectorEnv: Gymnasium's vector conventions, seeded parity with N single envs, SB3."""
import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import se3gym  # noqa: F401  (registers the env and its vector entry point)
from se3gym.envs.vector import SE3WaypointsVectorEnv, lane_info
from se3gym.envs.waypoints import SE3WaypointsEnv

from _env_helpers import tiny_generator

GEN = tiny_generator()
KW = dict(n_waypoints=2, max_steps_per_waypoint=3)


def _pair(n, mode, **kw):
    kw = {**KW, **kw}
    v = SE3WaypointsVectorEnv(n, GEN, autoreset_mode=mode, **kw)
    s = SyncVectorEnv([lambda: SE3WaypointsEnv(GEN, **kw) for _ in range(n)], autoreset_mode=mode)
    return v, s


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("physics, replan", [("ideal", None), ("realistic", None), ("ideal", 0.4)])
def test_lanes_fly_the_single_envs_episodes(mode, physics, replan):
    """Same seeds, same actions: the vector env's observations, rewards, ends and autoresets are
    SyncVectorEnv's over N single envs (to the float32 rounding of the batched network), through
    episode ends and autoresets (short episodes: 2 waypoints, 3 tries each), with replanning too."""
    v, s = _pair(3, mode, physics=physics, replan_fraction=replan)
    (o1, _), (o2, _) = v.reset(seed=7), s.reset(seed=7)
    np.testing.assert_allclose(o1, o2, rtol=1e-4, atol=1e-4)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(8):
        a = rng.uniform(-0.2, 0.2, size=v.action_space.shape).astype(np.float32)
        r1, r2 = v.step(a), s.step(a)
        np.testing.assert_allclose(r1[0], r2[0], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(r1[1], r2[1], rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(r1[2], r2[2])
        np.testing.assert_array_equal(r1[3], r2[3])
        done = r1[2] | r1[3]
        ends += int(done.sum())
        if mode == AutoresetMode.SAME_STEP and done.any():
            np.testing.assert_array_equal(r1[4]["_final_obs"], r2[4]["_final_obs"])
            for i in np.nonzero(done)[0]:
                np.testing.assert_allclose(r1[4]["final_obs"][i], r2[4]["final_obs"][i], rtol=1e-4, atol=1e-4)
                assert r1[4]["final_info"]["steps"][i] == r2[4]["final_info"]["steps"][i]
        for key in ("waypoint", "steps", "is_success"):
            if key in r2[4]:
                np.testing.assert_array_equal(r1[4]["_" + key], r2[4]["_" + key])
                np.testing.assert_array_equal(r1[4][key][r1[4]["_" + key]], r2[4][key][r2[4]["_" + key]])
    assert ends > 0  # the episodes ended and the lanes were reset
    v.close()
    s.close()


def test_make_vec_and_the_next_step_autoreset():
    v = gymnasium.make_vec("SE3Waypoints-v0", num_envs=2, vectorization_mode="vector_entry_point", generator=GEN,
                           n_waypoints=1, max_steps_per_waypoint=1)
    assert isinstance(v.unwrapped, SE3WaypointsVectorEnv) and v.num_envs == 2
    assert v.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, info = v.reset(seed=0)
    assert obs.shape == (2,) + v.single_observation_space.shape and obs.dtype == np.float32
    assert v.observation_space.contains(obs) and info["_waypoint"].all()
    zero = np.zeros(v.action_space.shape, dtype=np.float32)
    _, rew, term, trunc, info = v.step(zero)
    assert (term | trunc).all()  # one try at one waypoint: every episode ends here
    obs2, rew2, term2, trunc2, info2 = v.step(zero)  # the autoreset step: action ignored, reward 0
    assert (rew2 == 0).all() and not (term2 | trunc2).any()
    assert (info2["waypoint"] == 0).all() and "reward_terms" not in info2
    v.close()


def test_bad_input_is_refused():
    v = SE3WaypointsVectorEnv(2, GEN, **KW)
    with pytest.raises(RuntimeError, match="before reset"):
        v.step(np.zeros(v.action_space.shape, dtype=np.float32))
    v.reset(seed=0)
    with pytest.raises(ValueError, match="actions must have shape"):
        v.step(np.zeros((3,) + v.single_action_space.shape, dtype=np.float32))
    bad = np.zeros(v.action_space.shape, dtype=np.float32)
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        v.step(bad)
    with pytest.raises(ValueError, match="num_envs"):
        SE3WaypointsVectorEnv(0, GEN)
    with pytest.raises(ValueError, match="autoreset_mode"):
        SE3WaypointsVectorEnv(1, GEN, autoreset_mode="Sometimes")
    with pytest.raises(ValueError, match="does not render"):
        SE3WaypointsVectorEnv(1, GEN, render_mode="rgb_array")
    with pytest.raises(ValueError, match="unknown SE3Waypoints options"):
        SE3WaypointsVectorEnv(1, GEN, speed=3)
    with pytest.raises(ValueError, match="seed must be"):
        v.reset(seed=[1, 2, 3])


def test_reset_mask_resets_only_those_lanes():
    v = SE3WaypointsVectorEnv(3, GEN, **KW)
    obs, _ = v.reset(seed=1)
    v.step(np.zeros(v.action_space.shape, dtype=np.float32))
    steps_before = [e._steps for e in v.envs]
    obs2, info = v.reset(seed=[None, 5, None], options={"reset_mask": np.array([False, True, False])})
    assert [e._steps for e in v.envs] == [steps_before[0], 0, steps_before[2]]
    assert info["_waypoint"].tolist() == [False, True, False]
    single = SE3WaypointsEnv(GEN, **KW)
    np.testing.assert_allclose(obs2[1], single.reset(seed=5)[0], rtol=1e-4, atol=1e-4)


def test_sb3_vec_env_learns_and_reports_terminal_observations():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv

    from se3gym.envs.sb3 import SB3VecEnv

    venv = SB3VecEnv(2, seed=3, generator=GEN, n_waypoints=1, max_steps_per_waypoint=2)
    assert isinstance(venv, VecEnv) and venv.num_envs == 2
    obs = venv.reset()
    assert obs.shape == (2,) + venv.observation_space.shape
    ended = []
    for _ in range(4):
        obs, rew, done, infos = venv.step(np.zeros((2,) + venv.action_space.shape, dtype=np.float32))
        assert rew.shape == (2,) and done.shape == (2,) and len(infos) == 2
        for i in np.nonzero(done)[0]:
            assert infos[i]["terminal_observation"].shape == venv.observation_space.shape
            assert isinstance(infos[i]["TimeLimit.truncated"], bool)
            ended.append(i)
    assert ended
    assert venv.get_attr("cfg")[0].n_waypoints == 1 and venv.env_is_wrapped(object) == [False, False]
    model = PPO("MlpPolicy", venv, n_steps=4, batch_size=8, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=8)
    venv.close()


def test_lane_info_reads_the_masked_arrays():
    infos = {"a": np.array([1, 2]), "_a": np.array([True, False]), "d": {"x": np.array([3.0, 4.0]),
                                                                         "_x": np.array([False, True])},
             "_d": np.array([True, True])}
    assert lane_info(infos, 0) == {"a": 1, "d": {}}
    assert lane_info(infos, 1) == {"d": {"x": 4.0}}
