"""Fly flat references with the geometric controller in MuJoCo.

``Simulator`` keeps the vehicle state between flights (segment after segment, as the Gymnasium
environment flies them); ``fly(reference) -> FlightLog`` is a fresh ``Simulator`` started at the
reference's initial state, flying it once. The step loop of one vehicle lives in ``Simulator.fly``
(the numpy reference) and, compiled, in :mod:`quad_sim._loop` (the default; the same flights).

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
from quad_sim.physics import NOMINAL_DRAW, Aero, Randomization, Wind, WindProcess, aero_wrench
from quad_sim.reference import FlatReference
from quad_sim.so3np import exp as so3_exp

__all__ = ["Disturbance", "SimState", "Simulator", "concatenate_logs", "fly", "MAX_DT_CONTROL"]

#: Longest control period [s] (the Crazyflie's attitude loop needs >= 500 Hz).
MAX_DT_CONTROL = 0.002
#: A flight that starts on the ground has taken off once 5 cm above its start; contacts before that
#: (resting, bouncing on the soft contact) are no crash.
TAKEOFF_HEIGHT = 0.05


def _log_arrays(K: int) -> dict[str, np.ndarray]:
    """The per-sample arrays of a flight log (K samples), zeroed."""
    return {name: np.zeros((K,) + shape) for name, shape in (
        ("position", (3,)), ("velocity", (3,)), ("quat_wxyz", (4,)), ("rotation", (3, 3)), ("body_rates", (3,)),
        ("desired_rotation", (3, 3)), ("thrust", ()), ("moment", (3,)), ("rotor_thrust_cmd", (4,)),
        ("rotor_speed", (4,)), ("rotor_speed_cmd", (4,)), ("e_R", (3,)), ("e_omega", (3,)))}


def _check_loop(loop: str | None, controller: GeometricController | None = None) -> str:
    """The loop to fly with: ``loop`` checked, or the default; a controller whose control law is
    overridden (a subclass) is flown by the Python loop, which calls it."""
    from quad_sim import _loop

    custom = controller is not None and any(
        getattr(type(controller), name) is not getattr(GeometricController, name)
        for name in ("control", "control_batch", "allocate", "rotor_commands", "rotor_commands_batch"))
    if loop is None:
        return "python" if custom else _loop.default_loop()
    if loop not in _loop.LOOPS:
        raise ValueError(f"loop must be one of {_loop.LOOPS} or None, got {loop!r}")
    if loop == "compiled" and not _loop.available():
        raise ValueError(f"the compiled flight loop is unavailable here ({_loop.unavailable_reason()}); use loop='python'")
    if loop == "compiled" and custom:
        raise ValueError(f"the compiled loop flies GeometricController's own law; {type(controller).__name__} "
                         "overrides it: use loop='python'")
    return loop


def _copy_dicts(d: dict) -> dict:
    """A copy of nested dicts (their other values are immutable: numbers, strings, tuples, None)."""
    return {k: _copy_dicts(v) if isinstance(v, dict) else (list(v) if isinstance(v, list) else v) for k, v in d.items()}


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
        aero: rotor drag, translational lift and frame drag (``quad_sim.physics.Aero``), or None.
        wind: the air's velocity (``quad_sim.physics.Wind``: mean, Dryden turbulence, gusts), felt
            through ``aero``; None: still air. (``wind_force`` stays a plain external force.)
        latency_steps: the controller sees the measurements of this many control periods ago.
        motor_noise: std of white noise on the rotor speeds [rad/s] (thrust k_f (w + n)^2).
        randomize: per-reset draws of mass, inertia, thrust/moment coefficients, motor time
            constant, drag and mean wind (``quad_sim.physics.Randomization``), or None.
        seed: seed of the noise generator (same seed, same noise, same flight), an int >= 0; an
            environment passes its own generator to ``Simulator.reset`` instead.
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
    aero: Aero | None = None
    wind: Wind | None = None
    latency_steps: int = 0
    motor_noise: float = 0.0
    randomize: Randomization | None = None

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
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"Disturbance.seed must be an int >= 0, got {self.seed!r}")
        for name, cls in (("aero", Aero), ("wind", Wind), ("randomize", Randomization)):
            v = getattr(self, name)
            if v is not None and not isinstance(v, cls):
                raise ValueError(f"Disturbance.{name} must be a quad_sim.physics.{cls.__name__} or None, "
                                 f"got {type(v).__name__}")
        if (isinstance(self.latency_steps, bool) or not isinstance(self.latency_steps, (int, np.integer))
                or not 0 <= self.latency_steps <= 100):
            raise ValueError(f"Disturbance.latency_steps must be an int in 0..100, got {self.latency_steps!r}")
        if not (math.isfinite(self.motor_noise) and self.motor_noise >= 0):
            raise ValueError(f"Disturbance.motor_noise must be a finite std >= 0 [rad/s], got {self.motor_noise}")

    @property
    def has_mismatch(self) -> bool:
        return self.mass_scale != 1.0 or self.inertia_scale != (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class SimState:
    """The simulated vehicle's true state.

    Attributes:
        t: simulation time [s].
        position: (3,) world position [m]; v_world: (3,) world velocity [m/s].
        R: (3, 3) attitude, body to world; quat_wxyz: (4,) the same attitude as a quaternion.
        omega_body: (3,) body angular velocity [rad/s].
        rotor_speeds: (4,) rotor speeds [rad/s].
    """

    t: float
    position: np.ndarray
    v_world: np.ndarray
    R: np.ndarray
    quat_wxyz: np.ndarray
    omega_body: np.ndarray
    rotor_speeds: np.ndarray


class Simulator:
    """A stateful MuJoCo flight: reset once, then ``fly`` reference after reference, each flight
    continuing from the state the previous one ended in.

    Args:
        quad: the vehicle model the controller believes in; default ``Quadrotor.crazyflie()``.
        controller: default ``GeometricController(quad.params)``.
        disturbance: wind, model mismatch (simulated mass/inertia scaled) and sensor noise; default
            none. The noise restarts at every ``reset`` (from its ``rng`` argument, or seeded with
            ``Disturbance.seed``).
        dt_control: control period [s], at most 0.002 and a whole multiple of the physics timestep.
        divergence_bound: position error [m] beyond which a flight counts as diverged.
        floor_margin: depth [m] below z = 0 at which the body counts as below the floor.
        loop: ``"compiled"`` (the closed loop in one numba function, :mod:`quad_sim._loop`; the
            default where it is available) or ``"python"`` (the numpy reference loop); the same
            flights to rounding (tested). ``QUAD_SIM_LOOP=python`` makes the Python loop the default;
            a controller subclass that overrides the control law is flown by the Python loop.

    After a crash the simulator refuses to fly until the next ``reset``.
    """

    def __init__(self, quad: Quadrotor | None = None, controller: GeometricController | None = None, *,
                 disturbance: Disturbance | None = None, dt_control: float = MAX_DT_CONTROL,
                 divergence_bound: float = 1.0, floor_margin: float = 0.05, loop: str | None = None) -> None:
        quad = Quadrotor.crazyflie() if quad is None else quad
        self.quad = quad
        self.controller = GeometricController(quad.params) if controller is None else controller
        self.loop = _check_loop(loop, self.controller)
        self.disturbance = Disturbance() if disturbance is None else disturbance
        if not (0 < dt_control <= MAX_DT_CONTROL + 1e-12):
            raise ValueError(f"dt_control must lie in (0, {MAX_DT_CONTROL}] s (control at >= 500 Hz), got {dt_control}")
        if not divergence_bound > 0 or not floor_margin >= 0:
            raise ValueError("divergence_bound must be > 0 and floor_margin >= 0")
        dist = self.disturbance
        sim = quad
        if dist.has_mismatch or dist.randomize is not None:  # a private model: its parameters change
            p = quad.params
            sim = quad.with_params(mass=p.mass * dist.mass_scale, inertia=np.multiply(p.inertia, dist.inertia_scale))
        self.sim = sim
        self._nominal = (float(sim.model.body_mass[sim.body_id]), np.array(sim.model.body_inertia[sim.body_id]),
                         np.array(sim.model.actuator_gear[sim.actuator_ids, 5]))
        self.draw = dict(NOMINAL_DRAW)  # this episode's randomisation (nominal until a reset draws one)
        self._wind = None
        h = sim.timestep
        self.n_sub = int(round(dt_control / h))
        if self.n_sub < 1 or abs(self.n_sub * h - dt_control) > 1e-9:
            raise ValueError(f"dt_control={dt_control} s must be a whole multiple of the physics timestep {h} s")
        self.dt_control, self.divergence_bound, self.floor_margin = dt_control, divergence_bound, floor_margin
        self.model, self.data = sim.model, sim.make_data()
        self._renderer = None
        self._w = np.zeros(4)
        self.time = 0.0
        self.crash_reason: str | None = None
        self._ready = False

    # --- state ---------------------------------------------------------------------------------
    def _hover_speeds(self) -> np.ndarray:
        sp = self.sim.params
        m = float(self.sim.model.body_mass[self.sim.body_id])
        return np.full(4, math.sqrt(m * sp.gravity / (4 * sp.k_f * self.draw["thrust"])))

    def _apply_draw(self, rng: np.random.Generator) -> None:
        """Draw this episode's parameters (``Disturbance.randomize``) into the private model."""
        dist = self.disturbance
        self.draw = dist.randomize.draw(rng) if dist.randomize is not None else dict(NOMINAL_DRAW)
        if dist.randomize is not None:
            m0, J0, gear0 = self._nominal
            model, b = self.sim.model, self.sim.body_id
            model.body_mass[b] = m0 * self.draw["mass"]
            model.body_inertia[b] = J0 * self.draw["inertia"]
            model.actuator_gear[self.sim.actuator_ids, 5] = gear0 * self.draw["moment"] / self.draw["thrust"]
            mujoco.mj_setConst(model, self.data)  # derived masses and inertias follow
        wind = dist.wind
        extra = self.draw["wind"]
        if wind is None and not np.any(extra):
            self._wind = None
        else:
            wind = Wind() if wind is None else wind
            self._wind = WindProcess(wind, self.dt_control, rng, mean=np.asarray(wind.mean) + extra)
        self._aero = None if dist.aero is None else dist.aero.scaled(self.draw["drag"], self.draw["drag"])

    def reset(self, position, R, v_world, omega_body, rotor_speeds=None, t: float = 0.0, *,
              rng: np.random.Generator | None = None) -> SimState:
        """Put the vehicle in a state: position (3,) [m], R (3, 3) body to world, v_world (3,) [m/s],
        omega_body (3,) [rad/s], rotor_speeds (4,) [rad/s] (default: hover speeds of the simulated
        body), clock ``t`` [s]. Clears a crash and restarts the sensor noise: drawn from ``rng``
        when given (e.g. an environment's ``np_random``, so the noise follows its seed), otherwise
        from a fresh generator seeded with ``Disturbance.seed`` (same seed, same noise)."""
        vals = {}
        for name, v, shape in (("position", position, (3,)), ("R", R, (3, 3)), ("v_world", v_world, (3,)),
                               ("omega_body", omega_body, (3,)), ("rotor_speeds", rotor_speeds, (4,))):
            if v is None:
                if name == "rotor_speeds":
                    continue
                raise ValueError(f"Simulator.reset: {name} is required (an array of shape {shape}), got None")
            try:
                a = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"Simulator.reset: {name} must be numbers of shape {shape}, got {v!r}") from None
            if a.shape != shape:
                raise ValueError(f"Simulator.reset: {name} must have shape {shape}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"Simulator.reset: {name} must be finite, got NaN or Inf in {a.tolist()}")
            vals[name] = a
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise ValueError(f"Simulator.reset: rng must be a numpy Generator or None, got {type(rng).__name__}")
        R = vals["R"]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise ValueError("R must be a rotation matrix (orthonormal, det +1)")
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        sp = self.sim.params
        self._rng = np.random.default_rng(self.disturbance.seed) if rng is None else rng
        self._apply_draw(self._rng)  # parameters first: the hover speeds depend on them
        w = vals.get("rotor_speeds", self._hover_speeds())
        self._w = np.clip(w, sp.omega_min, sp.omega_max)
        mujoco.mj_resetData(self.model, self.data)  # also clears MuJoCo's warning counters
        d = self.data
        self.sim.set_state(d, vals["position"], R, vals["v_world"], vals["omega_body"])
        d.xfrc_applied[self.sim.body_id, :3] = self.disturbance.wind_force
        d.xfrc_applied[self.sim.body_id, 3:] = self.disturbance.wind_torque
        self._history = []  # measurements of past control periods (Disturbance.latency_steps)
        self.controller.reset()
        self._wind_last = None
        self._airborne = d.ncon == 0  # started on the ground: airborne once TAKEOFF_HEIGHT above the start
        self._z_takeoff = float(vals["position"][2]) + TAKEOFF_HEIGHT
        self.time, self.crash_reason, self._ready = float(t), None, True
        return self.state()

    def reset_to_reference(self, reference: FlatReference, *, rng: np.random.Generator | None = None) -> SimState:
        """Reset to the reference's initial state (position, velocity, attitude and body rates from
        flatness), with rotor speeds at the thrusts that state needs, clock at ``reference.t[0]``."""
        if not isinstance(reference, FlatReference):
            raise ValueError(f"reference must be a FlatReference, got {type(reference).__name__}")
        sp = self.sim.params
        with np.errstate(divide="ignore", invalid="ignore"):
            ff0 = flat_to_state(reference.x_ddot[0], reference.x_dddot[0], reference.x_ddddot[0], reference.yaw[0],
                                reference.yaw_dot[0], reference.yaw_ddot[0], sp.mass, sp.inertia)
        if not (np.isfinite(ff0.R).all() and np.isfinite(ff0.omega).all()):
            raise ValueError(f"reference is singular for the quadrotor at t = {reference.t[0]:.4g} s "
                             "(free fall, x_ddot = -g e3, or thrust axis along the heading)")
        u0 = sp.mixer_inv @ np.concatenate(([ff0.thrust], ff0.moment))
        w = np.sqrt(np.clip(u0, sp.thrust_min, sp.thrust_max) / sp.k_f)
        return self.reset(reference.x[0], ff0.R, reference.x_dot[0], ff0.omega, w, t=float(reference.t[0]), rng=rng)

    def state(self) -> SimState:
        """The current true state (copies)."""
        if not self._ready:
            raise RuntimeError("Simulator.state() before reset()")
        a, b = self.sim.qpos_adr, self.sim.qvel_adr
        q = np.array(self.data.qpos[a + 3 : a + 7])
        R9 = np.zeros(9)
        mujoco.mju_quat2Mat(R9, q)
        return SimState(t=self.time, position=np.array(self.data.qpos[a : a + 3]),
                        v_world=np.array(self.data.qvel[b : b + 3]), R=R9.reshape(3, 3), quat_wxyz=q,
                        omega_body=np.array(self.data.qvel[b + 3 : b + 6]), rotor_speeds=self._w.copy())

    @property
    def crashed(self) -> bool:
        return self.crash_reason is not None

    # --- flying --------------------------------------------------------------------------------
    def _noise(self, K: int):
        """Sensor noise of K samples, drawn from the simulator's generator in a fixed order
        (position, velocity, attitude, rates; nothing is drawn for a std of 0), None where the std is 0."""
        dist = self.disturbance
        stds = (dist.position_noise, dist.velocity_noise, dist.attitude_noise, dist.rate_noise)
        n_x, n_v, n_R, n_w = (std * self._rng.standard_normal((K, 3)) if std > 0 else None for std in stds)
        return n_x, n_v, (None if n_R is None else so3_exp(n_R)), n_w

    def fly(self, reference: FlatReference) -> FlightLog:
        """Fly ``reference`` from the current state; returns this flight's log.

        The flight covers [t[0], t[-1]] of the reference on the control grid (K samples); the log's
        times are the simulator clock, which advances by (K - 1) dt_control. The state after the
        flight is the log's last sample (its command is logged, not applied).
        """
        p = self._prepare(reference)
        if self.loop == "compiled":
            from quad_sim._loop import fly_logs

            return fly_logs([self], [p], self.controller)[0]
        K, ref, ff = p.K, p.ref, p.ff
        n_x, n_v, E_R, n_w, motor_n, wind = p.n_x, p.n_v, p.E_R, p.n_w, p.motor_n, p.wind
        dt_control, controller, dist = self.dt_control, self.controller, self.disturbance
        aero, delay, history = self._aero, dist.latency_steps, self._history
        wind_log = np.zeros((K, 3)) if wind is not None else None
        aero_log = np.zeros((K, 3)) if aero is not None else None
        f_ext, tau_ext = np.asarray(dist.wind_force), np.asarray(dist.wind_torque)
        sim, data, model, sp = self.sim, self.data, self.model, self.sim.params
        L = _log_arrays(K)
        saturated = np.zeros(K, dtype=bool)
        a, b = sim.qpos_adr, sim.qvel_adr
        pos_v, quat_v = data.qpos[a : a + 3], data.qpos[a + 3 : a + 7]
        vel_v, rate_v = data.qvel[b : b + 3], data.qvel[b + 3 : b + 6]
        act_slice = self._act_slice
        alpha = math.exp(-sim.timestep / (sp.tau_motor * self.draw["motor_tau"]))
        k_f, n_sub, w = sp.k_f * self.draw["thrust"], self.n_sub, self._w
        rotor_xy, body = np.asarray(sp.rotor_xy), sim.body_id
        R9 = np.zeros(9)
        x_r, v_r, a_r, yaw_r, w_r, wd_r = ref.x, ref.x_dot, ref.x_ddot, ref.yaw.tolist(), ff.omega, ff.omega_dot
        airborne, z_takeoff = self._airborne, self._z_takeoff
        unstable, bad_ctrl = self._warnings()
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
            if delay:  # the controller acts on the measurement of `delay` control periods ago
                history.append((np.array(x_m), np.array(v_m), np.array(R_m), np.array(w_m)))
                if len(history) > delay + 1:
                    del history[0]
                x_m, v_m, R_m, w_m = history[0]
            thrusts, sat, f, M, R_d, e_R, e_w = controller.control(
                x_m, v_m, R_m, w_m, x_r[k], v_r[k], a_r[k], yaw_r[k], w_r[k], wd_r[k], dt_control)
            w_cmd = controller.rotor_commands(thrusts, w)
            if aero is not None:  # the air's wrench on the true state, held over the control period
                air = wind[k] if wind is not None else np.zeros(3)
                F_b, M_b = aero_wrench(aero, R, vel_v, rate_v, air, w, rotor_xy)
                data.xfrc_applied[body, :3] = f_ext + R @ F_b
                data.xfrc_applied[body, 3:] = tau_ext + R @ M_b
                aero_log[k] = R @ F_b
            if wind_log is not None:
                wind_log[k] = wind[k]
            L["desired_rotation"][k], L["thrust"][k], L["moment"][k] = R_d, f, M
            L["rotor_thrust_cmd"][k], L["rotor_speed_cmd"][k], L["e_R"][k], L["e_omega"][k] = thrusts, w_cmd, e_R, e_w
            saturated[k] = sat
            crash_reason = self._crash_check(pos_v, x_r[k], airborne)
            airborne = airborne or pos_v[2] > z_takeoff
            if crash_reason is not None:
                n_done = k + 1
                break
            if k == K - 1:
                break
            for _ in range(n_sub):
                w = w_cmd + (w - w_cmd) * alpha
                w_act = w if motor_n is None else np.maximum(w + motor_n[k], 0.0)
                data.ctrl[act_slice] = k_f * w_act * w_act
                mujoco.mj_step(model, data)

        self._w, self._airborne = w, airborne
        return self._finish(p, L, saturated, n_done, k, crash_reason, wind_log, aero_log)

    # --- the pieces every flight loop shares (this one and quad_sim.batch) ----------------------
    @property
    def _act_slice(self):
        act = self.sim.actuator_ids
        return slice(int(act[0]), int(act[0]) + 4) if np.all(np.diff(act) == 1) else act

    def _warnings(self):
        """MuJoCo's own checks are the cheap NaN test: a NaN/huge qpos, qvel or qacc makes it warn
        and reset the state to qpos0; a NaN ctrl makes it warn and apply 0. Either ends the flight."""
        Wn, data = mujoco.mjtWarning, self.data
        return [data.warning[i] for i in (Wn.mjWARN_BADQPOS, Wn.mjWARN_BADQVEL, Wn.mjWARN_BADQACC)], \
            data.warning[Wn.mjWARN_BADCTRL]

    def _crash_check(self, pos, x_ref, airborne: bool) -> str | None:
        """The crash reason of the state of one sample (its command is logged, never applied), or None."""
        if self.data.ncon and airborne:
            return "ground contact"
        if pos[2] < -self.floor_margin:
            return "below the floor"
        err = math.dist(pos, x_ref)
        if err > self.divergence_bound:
            return f"divergence: position error {err:.3g} m > {self.divergence_bound} m"
        return None

    def _prepare(self, reference: FlatReference):
        """Checks, the reference on the control grid with its flatness feed-forward, and this
        flight's random draws (sensor noise, motor noise, wind), in a fixed order."""
        from types import SimpleNamespace

        if not isinstance(reference, FlatReference):
            raise ValueError(f"reference must be a FlatReference, got {type(reference).__name__}")
        if not self._ready:
            raise RuntimeError("Simulator.fly() before reset()")
        if self.crashed:
            raise RuntimeError(f"the simulator crashed ({self.crash_reason}); reset() before flying again")
        dt_control, controller = self.dt_control, self.controller
        K = int(math.floor(reference.duration / dt_control + 1e-9)) + 1
        if K < 2:
            raise ValueError(f"reference lasts {reference.duration} s, shorter than one control period {dt_control} s")
        ref = reference.resample(reference.t[0] + dt_control * np.arange(K))
        t = self.time + dt_control * np.arange(K)
        cp = controller.params
        with np.errstate(divide="ignore", invalid="ignore"):
            ff = flat_to_state(ref.x_ddot, ref.x_dddot, ref.x_ddddot, ref.yaw, ref.yaw_dot, ref.yaw_ddot,
                               cp.mass, cp.inertia)
        bad = ~(np.isfinite(ff.omega_dot).all(-1) & np.isfinite(ff.R).all((-1, -2)))
        if bad.any():
            raise ValueError(f"reference is singular for the quadrotor at t = {ref.t[bad][0]:.4g} s "
                             "(free fall, x_ddot = -g e3, or thrust axis along the heading)")
        n_x, n_v, E_R, n_w = self._noise(K)
        dist = self.disturbance
        motor_n = self._rng.standard_normal((K, 4)) * dist.motor_noise if dist.motor_noise > 0 else None
        wind = self._wind_samples(K)
        return SimpleNamespace(K=K, ref=ref, t=t, ff=ff, n_x=n_x, n_v=n_v, E_R=E_R, n_w=n_w, motor_n=motor_n,
                               wind=wind)

    def _wind_samples(self, K: int) -> np.ndarray | None:
        """(K, 3) air velocity of the next K samples, None in still air. A flight starts where the
        last one ended, so its first sample is that flight's last."""
        if self._wind is None:
            return None
        last = self._wind_last
        wind = self._wind.sample(K) if last is None else np.vstack([last[None], self._wind.sample(K - 1)])
        self._wind_last = wind[-1]
        return wind

    def _finish(self, p, L, saturated, n_done: int, k: int, crash_reason, wind_log, aero_log) -> FlightLog:
        """Close a flight of ``_prepare``'s ``p`` after sample ``k``: the simulator's clock and crash
        state, and the log of the first ``n_done`` samples."""
        t, ref = p.t, p.ref
        crashed = crash_reason is not None
        self.crash_reason = crash_reason
        self.time = float(t[k])
        keep = slice(0, n_done)
        return FlightLog(
            t=t[keep], ref_position=np.array(ref.x[keep]), ref_velocity=np.array(ref.x_dot[keep]),
            ref_yaw=np.array(ref.yaw[keep]), saturated=saturated[keep],
            **{name: arr[keep] for name, arr in L.items()},
            crashed=crashed, crash_reason=crash_reason, crash_time=float(t[k]) if crashed else None,
            wind=None if wind_log is None else wind_log[keep], aero_force=None if aero_log is None else aero_log[keep],
            dt_control=self.dt_control,
            meta=self._meta(),
        )

    def _meta(self) -> dict:
        """A flight log's ``meta`` (the dataclass conversions are cached: they cost more than a
        short compiled flight)."""
        key = (self.disturbance, self.controller.config)
        if getattr(self, "_meta_key", None) != key:
            self._meta_key = key
            self._meta_cache = {"model": self.sim.source, "disturbance": asdict(self.disturbance),
                                "controller": asdict(self.controller.config), "physics_timestep": self.sim.timestep,
                                "rotor_xy": self.sim.params.rotor_xy}
        return _copy_dicts(self._meta_cache)

    def open_loop(self, rotor_speed_cmd) -> dict[str, np.ndarray]:
        """Fly rotor-speed commands without the controller: an interface to compare the dynamics
        with another simulator's on the same inputs.

        Args:
            rotor_speed_cmd: (K, 4) commanded rotor speeds [rad/s], one row per control period
                (clipped to the rotor-speed range; the motors lag them as in :meth:`fly`).

        Returns:
            dict of (K + 1, ...) arrays: ``t``, ``position``, ``v_world``, ``quat_wxyz``,
            ``omega_body``, ``rotor_speeds``, ``wind`` (world air velocity [m/s]), ``force``
            and ``torque`` (the applied external wrench of each period, world frame [N], [N m]).
            Aerodynamics, wind, motor noise and randomised parameters act as in :meth:`fly`;
            sensing (noise, latency) does not, nor do the crash checks.
        """
        if not self._ready:
            raise RuntimeError("Simulator.open_loop() before reset()")
        cmd = np.asarray(rotor_speed_cmd, dtype=float)
        if cmd.ndim != 2 or cmd.shape[1] != 4 or not np.all(np.isfinite(cmd)):
            raise ValueError(f"rotor_speed_cmd must be a finite (K, 4) array [rad/s], got shape {cmd.shape}")
        sim, data, model, sp = self.sim, self.data, self.model, self.sim.params
        dist, K = self.disturbance, cmd.shape[0]
        cmd = np.clip(cmd, sp.omega_min, sp.omega_max)
        wind = self._wind_samples(K + 1)
        wind = np.zeros((K + 1, 3)) if wind is None else wind
        motor_n = self._rng.standard_normal((K, 4)) * dist.motor_noise if dist.motor_noise > 0 else None
        alpha = math.exp(-sim.timestep / (sp.tau_motor * self.draw["motor_tau"]))
        k_f, w = sp.k_f * self.draw["thrust"], self._w
        names = ("t", "position", "v_world", "quat_wxyz", "omega_body", "rotor_speeds")
        out = {n: [] for n in names + ("force", "torque")}
        rotor_xy, body = np.asarray(sp.rotor_xy), sim.body_id
        for k in range(K + 1):
            st = self.state()
            for n in names:
                out[n].append(getattr(st, n) if n != "t" else self.time)
            F, T = np.array(dist.wind_force), np.array(dist.wind_torque)
            if self._aero is not None:
                F_b, M_b = aero_wrench(self._aero, st.R, st.v_world, st.omega_body, wind[k], w, rotor_xy)
                F, T = F + st.R @ F_b, T + st.R @ M_b
            out["force"].append(F)
            out["torque"].append(T)
            if k == K:
                break
            data.xfrc_applied[body, :3], data.xfrc_applied[body, 3:] = F, T
            for _ in range(self.n_sub):
                w = cmd[k] + (w - cmd[k]) * alpha
                w_act = w if motor_n is None else np.maximum(w + motor_n[k], 0.0)
                data.ctrl[sim.actuator_ids] = k_f * w_act * w_act
                mujoco.mj_step(model, data)
            self._w = w
            self.time += self.dt_control
        res = {n: np.array(v) for n, v in out.items()}
        res["wind"] = wind
        return res

    def state_log(self) -> FlightLog:
        """A one-sample :class:`FlightLog` of the current state (its own reference, the rotor speeds
        as they are): what a replay shows before anything was flown, e.g. right after ``reset``."""
        s = self.state()
        sp = self.sim.params
        thrusts = sp.k_f * s.rotor_speeds**2
        one = lambda a: np.asarray(a, dtype=float)[None]  # noqa: E731
        return FlightLog(
            t=np.array([s.t]), position=one(s.position), velocity=one(s.v_world), quat_wxyz=one(s.quat_wxyz),
            rotation=one(s.R), body_rates=one(s.omega_body), ref_position=one(s.position), ref_velocity=one(s.v_world),
            ref_yaw=np.array([math.atan2(s.R[1, 0], s.R[0, 0])]), desired_rotation=one(s.R),
            thrust=np.array([float(thrusts.sum())]), moment=np.zeros((1, 3)), rotor_thrust_cmd=one(thrusts),
            rotor_speed=one(s.rotor_speeds), rotor_speed_cmd=one(s.rotor_speeds), e_R=np.zeros((1, 3)),
            e_omega=np.zeros((1, 3)), saturated=np.zeros(1, dtype=bool), dt_control=self.dt_control,
            meta={"model": self.sim.source, "disturbance": asdict(self.disturbance), "rotor_xy": sp.rotor_xy},
        )

    # --- rendering -----------------------------------------------------------------------------
    def render(self, width: int = 320, height: int = 240, camera: "str | int | mujoco.MjvCamera" = -1, *,
               markers=None, path=None) -> np.ndarray:
        """(height, width, 3) uint8 image of the current state (MuJoCo's offscreen renderer); ``camera``
        a model camera (name or id, -1 the free camera) or an ``mujoco.MjvCamera``. ``markers``
        (P, 3) world points drawn as orange spheres (e.g. waypoints), ``path`` (M, 3) a world
        polyline drawn as a thin blue tube (e.g. the current plan).

        Needs a GL context: set ``MUJOCO_GL=egl`` (or ``osmesa``) before mujoco is first imported on
        a machine without a display. Raises ``RuntimeError`` naming the cause when none can be made.
        """
        if not self._ready:
            raise RuntimeError("Simulator.render() before reset()")
        if self._renderer is None or (self._renderer.width, self._renderer.height) != (width, height):
            self.close()
            from quad_sim._gl import load_llvm_users_first

            load_llvm_users_first()
            try:
                self._renderer = mujoco.Renderer(self.model, height, width)
            except Exception as exc:  # no display / no EGL / no OSMesa: mujoco raises several types
                raise RuntimeError(f"MuJoCo cannot render here ({type(exc).__name__}: {exc}); set MUJOCO_GL=egl "
                                   "or MUJOCO_GL=osmesa before importing mujoco") from exc
        self._renderer.update_scene(self.data, camera=camera)
        scn = self._renderer.scene
        eye = np.eye(3).reshape(-1)
        for p in ([] if markers is None else np.asarray(markers, dtype=float).reshape(-1, 3)):
            if scn.ngeom >= scn.maxgeom:
                break
            mujoco.mjv_initGeom(scn.geoms[scn.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.025, 0.0, 0.0]), p,
                                eye, np.array([1.0, 0.55, 0.0, 0.9], dtype=np.float32))
            scn.ngeom += 1
        if path is not None:
            pts = np.asarray(path, dtype=float).reshape(-1, 3)
            pts = pts[np.unique(np.linspace(0, len(pts) - 1, min(len(pts), 200)).astype(int))]
            for a, b in zip(pts[:-1], pts[1:]):
                if scn.ngeom >= scn.maxgeom:
                    break
                g = scn.geoms[scn.ngeom]
                mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), eye,
                                    np.array([0.1, 0.35, 0.95, 0.9], dtype=np.float32))
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.004, a, b)
                scn.ngeom += 1
        return self._renderer.render()

    def close(self) -> None:
        """Free the renderer, if one was made."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def fly(
    reference: FlatReference,
    quad: Quadrotor | None = None,
    controller: GeometricController | None = None,
    *,
    disturbance: Disturbance | None = None,
    dt_control: float = MAX_DT_CONTROL,
    divergence_bound: float = 1.0,
    floor_margin: float = 0.05,
    rng: np.random.Generator | None = None,
    loop: str | None = None,
) -> FlightLog:
    """Fly ``reference`` and record the flight (a fresh :class:`Simulator`, flown once).

    Args:
        reference: the flat reference; the flight covers [t[0], t[-1]] on the control grid.
        quad: the simulated vehicle; default ``Quadrotor.crazyflie()``.
        controller: default ``GeometricController(quad.params)``; its params are the model it
            believes in (a ``Disturbance`` with mass/inertia scales changes only the simulated one).
        disturbance: wind, model mismatch and sensor noise; default none.
        dt_control: control period [s], at most 0.002 and a whole multiple of the physics timestep.
        divergence_bound: position error [m] beyond which the flight counts as diverged.
        floor_margin: depth [m] below z = 0 at which the body counts as below the floor.
        rng: the generator of every random draw (noise, turbulence, parameters); default one
            seeded with ``disturbance.seed``.
        loop: the flight loop, ``"compiled"`` or ``"python"`` (default: ``Simulator``'s).

    Returns:
        FlightLog. The vehicle starts at the reference's initial state: position, velocity, attitude
        and body rates from flatness, rotor speeds at the thrusts that state needs.
    """
    if not isinstance(reference, FlatReference):
        raise ValueError(f"reference must be a FlatReference, got {type(reference).__name__}")
    sim = Simulator(quad, controller, disturbance=disturbance, dt_control=dt_control,
                    divergence_bound=divergence_bound, floor_margin=floor_margin, loop=loop)
    K = int(math.floor(reference.duration / dt_control + 1e-9)) + 1
    if K < 2:
        raise ValueError(f"reference lasts {reference.duration} s, shorter than one control period {dt_control} s")
    sim.reset_to_reference(reference, rng=rng)
    return sim.fly(reference)


def concatenate_logs(logs: list[FlightLog]) -> FlightLog:
    """Segment logs of one ``Simulator`` flown back to back -> one log (a segment's first sample is
    dropped where it repeats the previous segment's last time). Crash fields from the last log."""
    if not logs:
        raise ValueError("concatenate_logs needs at least one log")
    arrays = [f for f in ("t", "position", "velocity", "quat_wxyz", "rotation", "body_rates", "ref_position",
                          "ref_velocity", "ref_yaw", "desired_rotation", "thrust", "moment", "rotor_thrust_cmd",
                          "rotor_speed", "rotor_speed_cmd", "e_R", "e_omega", "saturated")]
    parts, end = [], None
    for log in logs:
        start = 1 if end is not None and len(log) and abs(log.t[0] - end) < 1e-9 else 0
        parts.append({f: getattr(log, f)[start:] for f in arrays})
        end = log.t[-1] if len(log) else end
    last = logs[-1]
    optional = {}
    for f in ("wind", "aero_force"):  # kept where every segment has them
        if all(getattr(log, f) is not None for log in logs):
            starts = [1 if i and len(log) and abs(log.t[0] - logs[i - 1].t[-1]) < 1e-9 else 0
                      for i, log in enumerate(logs)]
            optional[f] = np.concatenate([getattr(log, f)[s0:] for log, s0 in zip(logs, starts)])
    return FlightLog(**{f: np.concatenate([p[f] for p in parts]) for f in arrays}, crashed=last.crashed,
                     crash_reason=last.crash_reason, crash_time=last.crash_time, dt_control=last.dt_control,
                     meta=dict(last.meta), **optional)
