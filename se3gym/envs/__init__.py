"""Gymnasium environments on the generator and quad_sim: ``SE3Waypoints-v0``
(:class:`se3gym.envs.waypoints.SE3WaypointsEnv`, registered on ``import se3gym``), the planning
units (:mod:`.units`), waypoint courses (:mod:`.course`) and course synthesis (:mod:`.synthesis`).

Submodules are imported on use, so ``se3gym.envs.units`` never pulls in gymnasium.
"""
