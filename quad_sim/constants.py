"""Every MJCF name and file path used by quad_sim, in one place.

Ids are looked up by these names when a model is loaded (``quad_sim.model``); no other module
spells an MJCF name.
"""
from __future__ import annotations

#: The shipped Crazyflie 2.1 Brushless-class model, under the repository's ``assets/``.
MODEL_FILE = "crazyflie.xml"

#: The vehicle body (its frame is the body frame: origin at the centre of mass, z along thrust).
BODY = "cf"
#: The free joint of the vehicle: qpos = (position [m], quat_wxyz), qvel = (v_world, omega_body).
FREE_JOINT = "cf_root"
#: The collision geometry of the vehicle (the only vehicle geom that takes part in contacts).
COLLISION_GEOM = "cf_collision"
#: The ground plane.
FLOOR_GEOM = "floor"

#: Rotor sites and their actuators, rotor i at ROTOR_SITES[i] driven by ACTUATORS[i].
ROTOR_SITES = ("rotor0", "rotor1", "rotor2", "rotor3")
ACTUATORS = ("thrust0", "thrust1", "thrust2", "thrust3")

#: ``<custom><numeric>`` fields holding the rotor and motor figures that MJCF has no element for.
NUMERIC_K_F = "cf_k_f"            # thrust coefficient [N/(rad/s)^2]
NUMERIC_K_M = "cf_k_m"            # yaw-moment coefficient [N m/(rad/s)^2]
NUMERIC_OMEGA_MAX = "cf_omega_max"  # rotor speed limit [rad/s]
NUMERIC_OMEGA_MIN = "cf_omega_min"  # lowest rotor speed [rad/s]
NUMERIC_TAU_MOTOR = "cf_tau_motor"  # first-order motor time constant [s]
