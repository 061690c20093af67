"""stable-baselines3's ``VecEnv`` over :class:`~se3gym.envs.vector.SE3WaypointsVectorEnv`.

SB3 resets a finished env in the same step and reads its last observation from
``infos[i]["terminal_observation"]``; so the vector env runs in Gymnasium's ``SAME_STEP`` autoreset
mode and its ``final_obs`` / ``final_info`` become those keys (truncations also set
``infos[i]["TimeLimit.truncated"]``, which SB3 uses to bootstrap the value of a cut episode).
"""
from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from se3gym.envs.vector import SE3WaypointsVectorEnv, lane_info

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """``num_envs`` SE3Waypoints lanes as one SB3 ``VecEnv`` (keywords as
    :class:`SE3WaypointsVectorEnv`'s; ``seed``: lane i is seeded ``seed + i`` at the first reset)."""

    def __init__(self, num_envs: int, *, seed: int | None = None, **kwargs) -> None:
        kwargs.pop("autoreset_mode", None)
        self.venv = SE3WaypointsVectorEnv(num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions: np.ndarray | None = None
        if seed is not None:
            self.seed(seed)

    def reset(self):
        seeds = [self._seeds[i] if self._seeds else None for i in range(self.num_envs)]
        options = self._options[0] if self._options and self._options[0] else None
        obs, _ = self.venv.reset(seed=seeds if any(s is not None for s in seeds) else None, options=options)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape((self.num_envs,) + self.action_space.shape)

    def step_wait(self):
        obs, rew, term, trunc, infos = self.venv.step(self._actions)
        out = [lane_info(infos, i) for i in range(self.num_envs)]
        for i in np.nonzero(term | trunc)[0]:
            info = lane_info(infos["final_info"], i)
            info["terminal_observation"] = infos["final_obs"][i]
            info["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            out[i] = info
        return obs, rew.astype(np.float32), term | trunc, out

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv.envs[i], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name, value, indices=None) -> None:
        for i in self._get_indices(indices):
            setattr(self.venv.envs[i], attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        return [getattr(self.venv.envs[i], method_name)(*method_args, **method_kwargs)
                for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._get_indices(indices)]
