"""Fly a flat reference with the geometric controller in MuJoCo: ``fly(reference) -> FlightLog``.

The step loop (per control period ``dt_control``, split into physics steps of the model's timestep):
measure the state (plus seeded sensor noise, if any), run the controller, turn its rotor-thrust
demand into rotor-speed commands, then per physics step integrate the first-order motors exactly,
``w <- w_cmd + (w − w_cmd) exp(−h/tau_motor)`` (commands already clipped to the rotor-speed range),
set each actuator's ctrl to k_f w^2 and call ``mj_step``. The flight ends cleanly, with
``crashed=True`` and a reason, on ground contact after take-off (``TAKEOFF_HEIGHT``), a fall below the floor, a position
error beyond ``divergence_bound``, a non-finite rotor command, or MuJoCo's reset on a NaN or huge
position, velocity or acceleration.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from quad_sim.controller import GeometricController
from quad_sim.flatness import flat_to_state
from quad_sim.log import FlightLog
from quad_sim.model import Quadrotor
from quad_sim.reference import FlatReference
from quad_sim.so3np import exp as so3_exp

__all__ = ["Disturbance", "fly", "MAX_DT_CONTROL"]

#: Longest control period [s] (the Crazyflie's attitude loop needs >= 500 Hz).
MAX_DT_CONTROL = 0.002
#: A flight that starts on the ground has taken off once 5 cm above its start; contacts before that
#: (resting, bouncing on the soft contact) are no crash.
TAKEOFF_HEIGHT = 0.05


def _tuple3(v, name: str) -> tuple[float, float, float]:
    a = np.broadcast_to(np.asarray(v, dtype=float), (3,))
    if not np.all(np.isfinite(a)):
        raise ValueError(f"Disturbance.{name} must be finite, got {v}")
    return tuple(float(x) for x in a)


@dataclass(frozen=True, kw_only=True)
class Disturbance:
    """What the world does to the flight beyond the nominal model; everything off by default.

    Attributes:
        wind_force: constant world force [N] at the centre of mass (e.g. steady wind), via
            ``data.xfrc_applied``.
        wind_torque: constant world torque [N m] on the body.
        mass_scale: simulated mass = mass_scale × model mass; the controller keeps the model's.
        inertia_scale: simulated principal inertia = inertia_scale × model inertia (scalar or 3).
        position_noise, velocity_noise: std of white measurement noise per axis [m], [m/s].
        attitude_noise: std per axis [rad] of a body-frame rotation error, R_meas = R exp(hat(n)).
        rate_noise: std per axis of body-rate noise [rad/s].
        seed: seed of the noise generator (same seed, same noise, same flight).
    """

    wind_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mass_scale: float = 1.0
    inertia_scale: float | tuple[float, float, float] = 1.0
    position_noise: float = 0.0
    velocity_noise: float = 0.0
    attitude_noise: float = 0.0
    rate_noise: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "wind_force", _tuple3(self.wind_force, "wind_force"))
        object.__setattr__(self, "wind_torque", _tuple3(self.wind_torque, "wind_torque"))
        object.__setattr__(self, "inertia_scale", _tuple3(self.inertia_scale, "inertia_scale"))
        if not (math.isfinite(self.mass_scale) and self.mass_scale > 0) or min(self.inertia_scale) <= 0:
            raise ValueError("Disturbance.mass_scale and inertia_scale must be > 0")
        for name in ("position_noise", "velocity_noise", "attitude_noise", "rate_noise"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"Disturbance.{name} must be a finite std >= 0, got {v}")

    @property
    def has_mismatch(self) -> bool:
        return self.mass_scale != 1.0 or self.inertia_scale != (1.0, 1.0, 1.0)


def _sensor_noise(dist: Disturbance, K: int):
    """Noise of K samples: position, velocity (K, 3), attitude error rotations (K, 3, 3), rates (K, 3);
    None where the std is 0. All four are drawn, in this order, so a seed fixes every one of them."""
    rng = np.random.default_rng(dist.seed)
    z = [rng.standard_normal((K, 3)) for _ in range(4)]
    stds = (dist.position_noise, dist.velocity_noise, dist.attitude_noise, dist.rate_noise)
    n_x, n_v, n_R, n_w = (std * zi if std > 0 else None for std, zi in zip(stds, z))
    return n_x, n_v, (None if n_R is None else so3_exp(n_R)), n_w


def fly(
    reference: FlatReference,
    quad: Quadrotor | None = None,
    controller: GeometricController | None = None,
    *,
    disturbance: Disturbance | None = None,
    dt_control: float = MAX_DT_CONTROL,
    divergence_bound: float = 1.0,
    floor_margin: float = 0.05,
) -> FlightLog:
    """Fly ``reference`` and record the flight.

    Args:
        reference: the flat reference; the flight covers [t[0], t[-1]] on the control grid.
        quad: the simulated vehicle; default ``Quadrotor.crazyflie()``.
        controller: default ``GeometricController(quad.params)``; its params are the model it
            believes in (a ``Disturbance`` with mass/inertia scales changes only the simulated one).
        disturbance: wind, model mismatch and sensor noise; default none.
        dt_control: control period [s], at most 0.002 and a whole multiple of the physics timestep.
        divergence_bound: position error [m] beyond which the flight counts as diverged.
        floor_margin: depth [m] below z = 0 at which the body counts as below the floor.

    Returns:
        FlightLog. The vehicle starts at the reference's initial state: position, velocity, attitude
        and body rates from flatness, rotor speeds at the thrusts that state needs.
    """
    if not isinstance(reference, FlatReference):
        raise ValueError(f"reference must be a FlatReference, got {type(reference).__name__}")
    quad = Quadrotor.crazyflie() if quad is None else quad
    controller = GeometricController(quad.params) if controller is None else controller
    dist = Disturbance() if disturbance is None else disturbance
    if not (0 < dt_control <= MAX_DT_CONTROL + 1e-12):
        raise ValueError(f"dt_control must lie in (0, {MAX_DT_CONTROL}] s (control at >= 500 Hz), got {dt_control}")
    if not divergence_bound > 0 or not floor_margin >= 0:
        raise ValueError("divergence_bound must be > 0 and floor_margin >= 0")
    sim = quad
    if dist.has_mismatch:
        p = quad.params
        sim = quad.with_params(mass=p.mass * dist.mass_scale, inertia=np.multiply(p.inertia, dist.inertia_scale))
    h = sim.timestep
    n_sub = int(round(dt_control / h))
    if n_sub < 1 or abs(n_sub * h - dt_control) > 1e-9:
        raise ValueError(f"dt_control={dt_control} s must be a whole multiple of the physics timestep {h} s")

    K = int(math.floor(reference.duration / dt_control + 1e-9)) + 1
    if K < 2:
        raise ValueError(f"reference lasts {reference.duration} s, shorter than one control period {dt_control} s")
    t = reference.t[0] + dt_control * np.arange(K)
    ref = reference.resample(t)
    cp = controller.params
    with np.errstate(divide="ignore", invalid="ignore"):
        ff = flat_to_state(ref.x_ddot, ref.x_dddot, ref.x_ddddot, ref.yaw, ref.yaw_dot, ref.yaw_ddot,
                           cp.mass, cp.inertia)
    bad = ~(np.isfinite(ff.omega_dot).all(-1) & np.isfinite(ff.R).all((-1, -2)))
    if bad.any():
        raise ValueError(f"reference is singular for the quadrotor at t = {t[bad][0]:.4g} s "
                         "(free fall, x_ddot = -g e3, or thrust axis along the heading)")

    # initial state: the reference's, with rotor speeds at the thrusts the simulated body needs
    sp = sim.params
    ff0 = flat_to_state(ref.x_ddot[0], ref.x_dddot[0], ref.x_ddddot[0], ref.yaw[0], ref.yaw_dot[0],
                        ref.yaw_ddot[0], sp.mass, sp.inertia)
    u0 = sp.mixer_inv @ np.concatenate(([ff0.thrust], ff0.moment))
    w = np.sqrt(np.clip(u0, sp.thrust_min, sp.thrust_max) / sp.k_f)
    model, data = sim.model, sim.make_data()
    sim.set_state(data, ref.x[0], ff.R[0], ref.x_dot[0], ff.omega[0])
    data.xfrc_applied[sim.body_id, :3] = dist.wind_force
    data.xfrc_applied[sim.body_id, 3:] = dist.wind_torque

    n_x, n_v, E_R, n_w = _sensor_noise(dist, K)

    L = {name: np.zeros((K,) + shape) for name, shape in (
        ("position", (3,)), ("velocity", (3,)), ("quat_wxyz", (4,)), ("rotation", (3, 3)), ("body_rates", (3,)),
        ("desired_rotation", (3, 3)), ("thrust", ()), ("moment", (3,)), ("rotor_thrust_cmd", (4,)),
        ("rotor_speed", (4,)), ("rotor_speed_cmd", (4,)), ("e_R", (3,)), ("e_omega", (3,)))}
    saturated = np.zeros(K, dtype=bool)
    a, b = sim.qpos_adr, sim.qvel_adr
    pos_v, quat_v = data.qpos[a : a + 3], data.qpos[a + 3 : a + 7]
    vel_v, rate_v = data.qvel[b : b + 3], data.qvel[b + 3 : b + 6]
    act = sim.actuator_ids
    act_slice = slice(int(act[0]), int(act[0]) + 4) if np.all(np.diff(act) == 1) else act
    alpha = math.exp(-h / sp.tau_motor)
    k_f = sp.k_f
    R9 = np.zeros(9)
    x_r, v_r, a_r, yaw_r, w_r, wd_r = ref.x, ref.x_dot, ref.x_ddot, ref.yaw.tolist(), ff.omega, ff.omega_dot
    airborne = data.ncon == 0  # started on the ground: airborne once TAKEOFF_HEIGHT above the start
    z_takeoff = float(pos_v[2]) + TAKEOFF_HEIGHT
    W = mujoco.mjtWarning
    # MuJoCo's own checks are the cheap NaN test: a NaN/huge qpos, qvel or qacc makes it warn and
    # reset the state to qpos0; a NaN ctrl makes it warn and apply 0. Either ends the flight here.
    unstable = [data.warning[i] for i in (W.mjWARN_BADQPOS, W.mjWARN_BADQVEL, W.mjWARN_BADQACC)]
    bad_ctrl = data.warning[W.mjWARN_BADCTRL]
    crash_reason, n_done, k = None, K, 0
    for k in range(K):
        if bad_ctrl.number:
            crash_reason, n_done = "non-finite rotor command", k
            break
        if unstable[0].number or unstable[1].number or unstable[2].number:
            crash_reason, n_done = "simulation unstable (MuJoCo reset the state on a NaN or huge value)", k
            break
        mujoco.mju_quat2Mat(R9, quat_v)
        R = R9.reshape(3, 3)
        L["position"][k], L["velocity"][k], L["quat_wxyz"][k] = pos_v, vel_v, quat_v
        L["rotation"][k], L["body_rates"][k], L["rotor_speed"][k] = R, rate_v, w
        x_m = pos_v if n_x is None else pos_v + n_x[k]
        v_m = vel_v if n_v is None else vel_v + n_v[k]
        R_m = R if E_R is None else R @ E_R[k]
        w_m = rate_v if n_w is None else rate_v + n_w[k]
        thrusts, sat, f, M, R_d, e_R, e_w = controller.control(
            x_m, v_m, R_m, w_m, x_r[k], v_r[k], a_r[k], yaw_r[k], w_r[k], wd_r[k])
        w_cmd = controller.rotor_commands(thrusts, w)
        L["desired_rotation"][k], L["thrust"][k], L["moment"][k] = R_d, f, M
        L["rotor_thrust_cmd"][k], L["rotor_speed_cmd"][k], L["e_R"][k], L["e_omega"][k] = thrusts, w_cmd, e_R, e_w
        saturated[k] = sat
        # crash checks on the state of sample k (its command is logged, never applied)
        ncon = data.ncon
        if ncon and airborne:
            crash_reason = "ground contact"
        elif pos_v[2] < -floor_margin:
            crash_reason = "below the floor"
        else:
            err = math.dist(pos_v, x_r[k])
            if err > divergence_bound:
                crash_reason = f"divergence: position error {err:.3g} m > {divergence_bound} m"
        airborne = airborne or pos_v[2] > z_takeoff
        if crash_reason is not None:
            n_done = k + 1
            break
        if k == K - 1:
            break
        for _ in range(n_sub):
            w = w_cmd + (w - w_cmd) * alpha
            data.ctrl[act_slice] = k_f * w * w
            mujoco.mj_step(model, data)

    crashed = crash_reason is not None
    keep = slice(0, n_done)
    return FlightLog(
        t=t[keep], ref_position=np.array(ref.x[keep]), ref_velocity=np.array(ref.x_dot[keep]),
        ref_yaw=np.array(ref.yaw[keep]), saturated=saturated[keep],
        **{name: arr[keep] for name, arr in L.items()},
        crashed=crashed, crash_reason=crash_reason, crash_time=float(t[k]) if crashed else None,
        dt_control=dt_control,
        meta={"model": sim.source, "disturbance": asdict(dist), "controller": asdict(controller.config),
              "physics_timestep": h, "rotor_xy": sp.rotor_xy},
    )
