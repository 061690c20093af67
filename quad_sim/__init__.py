"""quad_sim: a MuJoCo Crazyflie-class quadrotor flown by a geometric SE(3) controller.

``fly(FlatReference) -> FlightLog``; ``Simulator`` flies segment after segment, keeping the state; ``FlightLog.to_rerun(path)`` writes a Rerun replay.
quad_sim may import ``se3gym.geometry`` and ``se3gym.trajectory``, nothing further right.
"""
from quad_sim._gl import choose_headless_gl as _choose_headless_gl

_choose_headless_gl()  # before mujoco is first imported: offscreen rendering works headless

# ruff: noqa: E402  (the imports below load mujoco, so they follow the GL choice)
from quad_sim.batch import BatchSimulator
from quad_sim.controller import ControllerConfig, GeometricController, attitude_error
from quad_sim.flatness import FlatState, attitude_from_force, flat_to_state, reference_from_twist
from quad_sim.flight import Disturbance, SimState, Simulator, fly
from quad_sim.log import FlightLog
from quad_sim.model import QuadParams, Quadrotor
from quad_sim.physics import Aero, Gusts, Randomization, Turbulence, Wind
from quad_sim.presets import PRESETS, controller_config, preset
from quad_sim.reference import FlatReference

__all__ = [
    "Aero", "BatchSimulator", "Gusts", "PRESETS", "Randomization", "Turbulence", "Wind", "controller_config", "preset",
    "ControllerConfig", "Disturbance", "FlatReference", "FlatState", "FlightLog", "GeometricController",
    "QuadParams", "Quadrotor", "SimState", "Simulator", "attitude_error", "attitude_from_force", "flat_to_state", "fly",
    "reference_from_twist",
]
