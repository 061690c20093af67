"""The simulated quadrotor: parameters read from the MJCF model, the mixer and its inverse.

``Quadrotor.crazyflie()`` loads ``assets/crazyflie.xml``; every figure (mass, inertia, rotor
positions, k_f, k_m, rotor-speed range, motor time constant) is read from that one file, so the
parameters the controller assumes and the ones MuJoCo simulates cannot drift apart unless a
``Disturbance`` makes them differ on purpose.

Mixer: rotor thrusts ``f_rot = (f_0, .., f_3)`` [N] -> wrench ``u = (f, M_x, M_y, M_z)``
(collective thrust [N] along body z, body moments [N m]) with ``u = mixer @ f_rot``:
``f = Σ f_i``, ``M_x = Σ y_i f_i``, ``M_y = −Σ x_i f_i``, ``M_z = Σ s_i (k_m/k_f) f_i``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import math

import mujoco
import numpy as np

from quad_sim import constants as C

GRAVITY = 9.81  # [m/s^2], world z is up


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, kw_only=True)
class QuadParams:
    """Physical parameters of a quadrotor (SI units).

    Attributes:
        mass: [kg].
        inertia: principal moments (J_xx, J_yy, J_zz) [kg m^2] in body axes.
        rotor_xy: rotor positions ((x_0, y_0), .., (x_3, y_3)) [m] in the body frame (rotor plane z = 0).
        yaw_sign: s_i = +1 if rotor i's reaction torque on the body is +z (clockwise rotor), else −1.
        k_f: thrust coefficient [N/(rad/s)^2], f_i = k_f w_i^2.
        k_m: yaw-moment coefficient [N m/(rad/s)^2], reaction torque s_i k_m w_i^2.
        omega_min, omega_max: rotor-speed range [rad/s].
        tau_motor: first-order motor time constant [s] on rotor speed.
        gravity: [m/s^2].
    """

    mass: float
    inertia: tuple[float, float, float]
    rotor_xy: tuple[tuple[float, float], ...]
    yaw_sign: tuple[int, ...]
    k_f: float
    k_m: float
    omega_min: float
    omega_max: float
    tau_motor: float
    gravity: float = GRAVITY

    def __post_init__(self) -> None:
        for name in ("mass", "k_f", "k_m", "omega_max", "tau_motor", "gravity"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"QuadParams.{name} must be finite and > 0, got {v}")
        if len(self.inertia) != 3 or not all(np.isfinite(j) and j > 0 for j in self.inertia):
            raise ValueError(f"QuadParams.inertia must be 3 positive numbers, got {self.inertia}")
        if len(self.rotor_xy) != 4 or any(len(p) != 2 for p in self.rotor_xy):
            raise ValueError(f"QuadParams.rotor_xy must be 4 (x, y) pairs, got {self.rotor_xy}")
        if len(self.yaw_sign) != 4 or any(s not in (-1, 1) for s in self.yaw_sign):
            raise ValueError(f"QuadParams.yaw_sign must be 4 entries of ±1, got {self.yaw_sign}")
        if not 0 <= self.omega_min < self.omega_max:
            raise ValueError(f"QuadParams needs 0 <= omega_min < omega_max, got {self.omega_min}, {self.omega_max}")
        if abs(np.linalg.det(self._mixer())) < 1e-12:
            raise ValueError("QuadParams: rotor layout gives a singular mixer")

    # --- derived figures -------------------------------------------------------------------------
    @property
    def J(self) -> np.ndarray:
        """(3, 3) inertia matrix [kg m^2] (a fresh array)."""
        return np.diag(np.asarray(self.inertia, dtype=float))

    @property
    def arm(self) -> float:
        """Mean distance centre -> rotor [m]."""
        return float(np.mean(np.hypot(*np.asarray(self.rotor_xy).T)))

    @property
    def thrust_min(self) -> float:
        """Least rotor thrust k_f omega_min^2 [N]."""
        return self.k_f * self.omega_min**2

    @property
    def thrust_max(self) -> float:
        """Largest rotor thrust k_f omega_max^2 [N]."""
        return self.k_f * self.omega_max**2

    @property
    def hover_omega(self) -> float:
        """Rotor speed [rad/s] at which four rotors carry the weight."""
        return float(np.sqrt(self.mass * self.gravity / (4 * self.k_f)))

    @property
    def thrust_to_weight(self) -> float:
        return 4 * self.thrust_max / (self.mass * self.gravity)

    def _mixer(self) -> np.ndarray:
        xy = np.asarray(self.rotor_xy, dtype=float)
        c = self.k_m / self.k_f
        return np.stack((np.ones(4), xy[:, 1], -xy[:, 0], c * np.asarray(self.yaw_sign, dtype=float)))

    @cached_property
    def mixer(self) -> np.ndarray:
        """(4, 4) read-only matrix: rotor thrusts [N] -> (f [N], M_x, M_y, M_z [N m])."""
        return _readonly(self._mixer())

    @cached_property
    def mixer_inv(self) -> np.ndarray:
        """(4, 4) read-only inverse of :attr:`mixer`: (f, M) -> rotor thrusts [N]."""
        return _readonly(np.linalg.inv(self._mixer()))


class Quadrotor:
    """A MuJoCo quadrotor: the compiled model, its parameters and the ids of its named parts.

    Use ``Quadrotor.crazyflie()`` or ``Quadrotor.from_xml(path)``. ``params`` is read from the model;
    ``with_params(...)`` gives a copy whose simulated mass/inertia differ (for model mismatch).
    """

    def __init__(self, model: mujoco.MjModel, params: QuadParams, source: str = "") -> None:
        self.model = model
        self.params = params
        self.source = source
        self.body_id = _id(model, mujoco.mjtObj.mjOBJ_BODY, C.BODY)
        self.joint_id = _id(model, mujoco.mjtObj.mjOBJ_JOINT, C.FREE_JOINT)
        self.collision_geom_id = _id(model, mujoco.mjtObj.mjOBJ_GEOM, C.COLLISION_GEOM)
        self.floor_geom_id = _id(model, mujoco.mjtObj.mjOBJ_GEOM, C.FLOOR_GEOM)
        self.actuator_ids = np.array([_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in C.ACTUATORS])
        self.qpos_adr = int(model.jnt_qposadr[self.joint_id])
        self.qvel_adr = int(model.jnt_dofadr[self.joint_id])
        if model.jnt_type[self.joint_id] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"joint {C.FREE_JOINT!r} must be a free joint")

    @classmethod
    def crazyflie(cls) -> "Quadrotor":
        """The shipped Crazyflie 2.1 Brushless-class model (``assets/crazyflie.xml``)."""
        from se3gym.paths import asset

        return cls.from_xml(asset(C.MODEL_FILE))

    @classmethod
    def from_xml(cls, path: str | Path) -> "Quadrotor":
        model = mujoco.MjModel.from_xml_path(str(path))
        return cls(model, params_from_model(model), source=str(path))

    @property
    def timestep(self) -> float:
        """Physics timestep [s]."""
        return float(self.model.opt.timestep)

    def with_params(self, *, mass: float | None = None, inertia=None) -> "Quadrotor":
        """A copy whose simulated body has the given mass [kg] and/or principal inertia [kg m^2]."""
        model = _copy_model(self.model)
        if mass is not None:
            model.body_mass[self.body_id] = mass
        if inertia is not None:
            model.body_inertia[self.body_id] = np.asarray(inertia, dtype=float)
        mujoco.mj_setConst(model, mujoco.MjData(model))
        return Quadrotor(model, params_from_model(model), source=self.source)

    def with_timestep(self, timestep: float) -> "Quadrotor":
        """A copy whose physics runs at ``timestep`` [s] (the shipped model: 0.001). The control
        period must stay a whole multiple of it; 0.002 (one physics step per 500 Hz control period)
        halves the cost of a flight (``se3gym bench flight`` measures what it costs in accuracy)."""
        if not (isinstance(timestep, (int, float)) and math.isfinite(timestep) and 0 < timestep <= 0.01):
            raise ValueError(f"timestep must be a number in (0, 0.01] s, got {timestep!r}")
        model = _copy_model(self.model)
        model.opt.timestep = float(timestep)
        return Quadrotor(model, params_from_model(model), source=self.source)

    def make_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)

    def set_state(self, data: mujoco.MjData, position, R, v_world, omega_body) -> None:
        """Write a state into ``data`` and run ``mj_forward``."""
        from quad_sim.so3np import R_to_quat_wxyz

        a, b = self.qpos_adr, self.qvel_adr
        data.qpos[a : a + 3] = position
        data.qpos[a + 3 : a + 7] = R_to_quat_wxyz(np.asarray(R, dtype=float))
        data.qvel[b : b + 3] = v_world
        data.qvel[b + 3 : b + 6] = omega_body
        mujoco.mj_forward(self.model, data)


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise ValueError(f"MJCF model has no {kind.name[6:].lower()} named {name!r}")
    return int(i)


def _copy_model(model: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.deepcopy(model)


def _numeric(model: mujoco.MjModel, name: str) -> float:
    _id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    return float(model.numeric(name).data[0])


def params_from_model(model: mujoco.MjModel) -> QuadParams:
    """Read :class:`QuadParams` from a compiled model, checking the actuators agree with it.

    Raises ``ValueError`` if a named part is missing, a rotor site is off the body or out of the
    rotor plane, or an actuator's gear/ctrlrange disagrees with k_m/k_f and k_f omega_max^2.
    """
    body = _id(model, mujoco.mjtObj.mjOBJ_BODY, C.BODY)
    k_f, k_m = _numeric(model, C.NUMERIC_K_F), _numeric(model, C.NUMERIC_K_M)
    omega_min, omega_max = _numeric(model, C.NUMERIC_OMEGA_MIN), _numeric(model, C.NUMERIC_OMEGA_MAX)
    tau = _numeric(model, C.NUMERIC_TAU_MOTOR)
    if not (np.allclose(model.opt.gravity[:2], 0) and model.opt.gravity[2] < 0):
        raise ValueError(f"gravity must point along world -z, got {model.opt.gravity}")
    if np.any(np.abs(model.body_ipos[body]) > 1e-12) or abs(model.body_iquat[body][0] - 1) > 1e-12:
        raise ValueError("the body frame must be the principal inertia frame at the centre of mass")
    xy, signs = [], []
    for site_name, act_name in zip(C.ROTOR_SITES, C.ACTUATORS):
        s = _id(model, mujoco.mjtObj.mjOBJ_SITE, site_name)
        a = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, act_name)
        if model.site_bodyid[s] != body or abs(model.site_pos[s][2]) > 1e-12 or abs(model.site_quat[s][0] - 1) > 1e-12:
            raise ValueError(f"rotor site {site_name!r} must sit on body {C.BODY!r} in the plane z = 0, unrotated")
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_SITE or model.actuator_trnid[a][0] != s:
            raise ValueError(f"actuator {act_name!r} must act at site {site_name!r}")
        gear = model.actuator_gear[a]
        if not np.allclose(gear[:5], [0, 0, 1, 0, 0]) or not np.isclose(abs(gear[5]), k_m / k_f, rtol=1e-6):
            raise ValueError(f"actuator {act_name!r}: gear must be (0 0 1 0 0 ±k_m/k_f), got {gear}")
        hi = model.actuator_ctrlrange[a][1]
        if not np.isclose(hi, k_f * omega_max**2, rtol=1e-5):
            raise ValueError(f"actuator {act_name!r}: ctrlrange must end at k_f omega_max^2 = {k_f * omega_max**2}")
        xy.append((float(model.site_pos[s][0]), float(model.site_pos[s][1])))
        signs.append(1 if gear[5] > 0 else -1)
    return QuadParams(
        mass=float(model.body_mass[body]),
        inertia=tuple(float(j) for j in model.body_inertia[body]),
        rotor_xy=tuple(xy),
        yaw_sign=tuple(signs),
        k_f=k_f,
        k_m=k_m,
        omega_min=omega_min,
        omega_max=omega_max,
        tau_motor=tau,
        gravity=float(-model.opt.gravity[2]),
    )

