"""``FlightLog``: everything one flight recorded, as numpy arrays sampled on the control grid."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quad_sim.so3np import angle

__all__ = ["FlightLog"]


@dataclass
class FlightLog:
    """A flight, K samples at the control rate (sample k: state measured at t[k] and the command
    computed from it). States are the true simulated ones (sensor noise, if any, only entered the
    controller).

    Attributes:
        t: (K,) time [s].
        position, velocity: (K, 3) world position [m] and velocity [m/s].
        quat_wxyz: (K, 4) attitude quaternion (w, x, y, z), body to world.
        rotation: (K, 3, 3) attitude matrix R, body to world.
        body_rates: (K, 3) body angular velocity Ω [rad/s].
        ref_position, ref_velocity: (K, 3) reference [m], [m/s].
        ref_yaw: (K,) reference heading [rad].
        desired_rotation: (K, 3, 3) the controller's R_d.
        thrust: (K,) collective thrust command [N]; moment: (K, 3) body moment command [N m].
        rotor_thrust_cmd: (K, 4) rotor thrusts the controller asked for [N].
        rotor_speed: (K, 4) simulated rotor speeds [rad/s]; rotor_speed_cmd: (K, 4) commands [rad/s].
        e_R: (K, 3) attitude error ½ vee(R_dᵀR − RᵀR_d); e_omega: (K, 3) rate error [rad/s].
        saturated: (K,) bool, the allocation had to change the demanded wrench.
        crashed: whether the flight ended early; crash_reason: why ("ground contact", "below the
            floor", "divergence: ...", "non-finite rotor command", "simulation unstable ..."),
            None if not crashed.
        crash_time: [s] or None.
        dt_control: control period [s]. meta: free-form facts (model file, disturbance, ...).
        wind: (K, 3) air velocity the vehicle felt [m/s], world frame, or None (still air).
        aero_force: (K, 3) aerodynamic force [N], world frame, or None (aerodynamics off).
    """

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    quat_wxyz: np.ndarray
    rotation: np.ndarray
    body_rates: np.ndarray
    ref_position: np.ndarray
    ref_velocity: np.ndarray
    ref_yaw: np.ndarray
    desired_rotation: np.ndarray
    thrust: np.ndarray
    moment: np.ndarray
    rotor_thrust_cmd: np.ndarray
    rotor_speed: np.ndarray
    rotor_speed_cmd: np.ndarray
    e_R: np.ndarray
    e_omega: np.ndarray
    saturated: np.ndarray
    crashed: bool = False
    crash_reason: str | None = None
    crash_time: float | None = None
    dt_control: float = 0.002
    meta: dict[str, Any] = field(default_factory=dict)
    wind: np.ndarray | None = None
    aero_force: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])

    # --- errors --------------------------------------------------------------------------------
    @property
    def position_error(self) -> np.ndarray:
        """(K, 3) position − reference [m]."""
        return self.position - self.ref_position

    @property
    def position_error_norm(self) -> np.ndarray:
        """(K,) |position − reference| [m]."""
        return np.linalg.norm(self.position_error, axis=-1)

    @property
    def rms_position_error(self) -> float:
        """Root-mean-square position error over the flight [m]."""
        return float(np.sqrt(np.mean(self.position_error_norm**2)))

    @property
    def max_position_error(self) -> float:
        """Largest position error over the flight [m]."""
        return float(np.max(self.position_error_norm))

    @property
    def attitude_error(self) -> np.ndarray:
        """(K,) angle between R and the controller's R_d [rad]."""
        return angle(np.swapaxes(self.desired_rotation, -1, -2) @ self.rotation)

    @property
    def rms_attitude_error(self) -> float:
        """RMS of :attr:`attitude_error` [rad]."""
        return float(np.sqrt(np.mean(self.attitude_error**2)))

    def settling_time(self, tol: float = 0.01, after: float | None = None) -> float:
        """Time [s] from ``after`` (default t[0]) until |position error| stays <= ``tol`` [m] for the
        rest of the flight; inf if the last sample is still outside."""
        start = self.t[0] if after is None else after
        e = self.position_error_norm
        out = np.nonzero((e > tol) & (self.t >= start))[0]
        if len(out) == 0:
            return 0.0
        if out[-1] == len(e) - 1:
            return float("inf")
        return float(self.t[out[-1] + 1] - start)

    @property
    def saturation_share(self) -> float:
        """Share of control steps at which the thrust allocation saturated, in [0, 1]."""
        return float(np.mean(self.saturated))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def twist(self) -> np.ndarray:
        """(K, 6) body twist xi = (Ω, Rᵀ v) [rad/s, m/s]."""
        v_body = np.einsum("kji,kj->ki", self.rotation, self.velocity)
        return np.concatenate((self.body_rates, v_body), -1)

    def summary(self) -> dict[str, Any]:
        """The scalar figures of the flight, JSON-ready (lengths in m, angles in rad)."""
        return {
            "duration_s": self.duration,
            "samples": len(self),
            "rms_position_error": self.rms_position_error,
            "max_position_error": self.max_position_error,
            "rms_attitude_error": self.rms_attitude_error,
            "saturation_share": self.saturation_share,
            "max_rotor_speed": float(np.max(self.rotor_speed)),
            "crashed": self.crashed,
            "crash_reason": self.crash_reason,
            "crash_time": self.crash_time,
        }

    def planned_vs_flown_attitude(self, t_plan: np.ndarray, R_plan: np.ndarray) -> np.ndarray:
        """(K,) angle [rad] between the planned attitude (``R_plan`` (M, 3, 3) at times ``t_plan`` (M,)
        on the flight's clock, interpolated on SO(3)) and the flown one at every sample: what a user
        who planned an SE(3) motion gets."""
        from quad_sim.so3np import exp as so3_exp, log as so3_log

        t_plan, R_plan = np.asarray(t_plan, dtype=float), np.asarray(R_plan, dtype=float)
        if t_plan.ndim != 1 or R_plan.shape != t_plan.shape + (3, 3) or t_plan.size < 2:
            raise ValueError(f"need t_plan (M,) and R_plan (M, 3, 3) with M >= 2, got {t_plan.shape}, {R_plan.shape}")
        t = np.clip(self.t, t_plan[0], t_plan[-1])
        j = np.clip(np.searchsorted(t_plan, t, side="right") - 1, 0, t_plan.size - 2)
        s = ((t - t_plan[j]) / (t_plan[j + 1] - t_plan[j]))[:, None]
        Rj = R_plan[j]
        rel = so3_log(np.swapaxes(Rj, -1, -2) @ R_plan[j + 1])
        R = Rj @ so3_exp(s * rel)
        return angle(np.swapaxes(R, -1, -2) @ self.rotation)

    # --- files ---------------------------------------------------------------------------------
    def to_rerun(self, path: str | Path, waypoints: np.ndarray | None = None, plan=None) -> Path:
        """Write a Rerun recording (``.rrd``) of this flight; ``plan``: optional ``(t (M,), g (M, 4, 4))``
        planned poses on the flight's clock, shown as the planned body frame beside the flown one
        (see :mod:`quad_sim.rerun_log`)."""
        from quad_sim.rerun_log import write_rrd

        return write_rrd(self, path, waypoints=waypoints, plan=plan)
