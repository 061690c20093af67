"""Register ``SE3Waypoints-v0`` with Gymnasium on ``import se3gym`` without importing Gymnasium.

``se3gym.geometry`` must stay free of gymnasium/mujoco (``docs/design.md``), yet ``import se3gym`` followed by
``gymnasium.make("SE3Waypoints-v0")`` must work. So: if gymnasium is already imported, register now;
otherwise a post-import hook registers the moment gymnasium's own import finishes.
(Gymnasium 1.x has no entry-point plugin loading any more, so an installed package cannot register
itself before it is imported; ``gymnasium.make("se3gym:SE3Waypoints-v0")`` imports it.)
"""
from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys

ENV_ID = "SE3Waypoints-v0"
ENTRY_POINT = "se3gym.envs.waypoints:SE3WaypointsEnv"
#: ``gymnasium.make_vec(ENV_ID, num_envs=N, vectorization_mode="vector_entry_point")``: N lanes with
#: batched proposals and flights (``se3gym.envs.vector``).
VECTOR_ENTRY_POINT = "se3gym.envs.vector:SE3WaypointsVectorEnv"
#: No ``TimeLimit``: the env truncates itself after ``max_steps_per_waypoint x K`` steps, so the
#: limit scales with the course (``gymnasium.make(..., max_episode_steps=N)`` still adds one).
MAX_EPISODE_STEPS = None


def register_envs() -> None:
    """Register the se3gym environments with gymnasium (idempotent)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT,
                           max_episode_steps=MAX_EPISODE_STEPS)


class _GymnasiumHook(importlib.abc.MetaPathFinder):
    """Finds nothing itself; wraps gymnasium's loader so registration runs after it executes."""

    def find_spec(self, fullname, path, target=None):
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)  # one shot: find the real spec with the remaining finders
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_register(module):
            exec_module(module)
            register_envs()

        spec.loader.exec_module = exec_then_register
        return spec


def install() -> None:
    if "gymnasium" in sys.modules:
        register_envs()
    elif not any(isinstance(f, _GymnasiumHook) for f in sys.meta_path):
        sys.meta_path.insert(0, _GymnasiumHook())
