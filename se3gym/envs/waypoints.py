"""``SE3Waypoints-v0``: fly a waypoint course segment by segment, the agent adding residuals to the
trajectory generator's plans (Gymnasium v5 style; registered on ``import se3gym``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

import quad_sim
from quad_sim.flatness import references_from_twists
from quad_sim.flight import concatenate_logs
from se3gym.envs.course import Course, check_random_course, check_twist_limits, pass_through_twists, random_course
from se3gym.envs.segment import feasibility, propose, resolve_generator
from se3gym.envs.synthesis import restrict
from se3gym.envs.units import QUAD_LENGTH_UNIT, PlanningUnits
from se3gym.trajectory import Boundary

__all__ = ["GENTLE", "REWARD_TERMS", "SE3WaypointsEnv", "WaypointsConfig"]

REWARD_TERMS = ("progress", "waypoint", "tracking", "violation", "time", "crash")
#: The gentle task (``gymnasium.make("SE3Waypoints-v0", **GENTLE)``): the ideal world at agility 1,
#: where the zero residual reaches every waypoint (the default before the agile, realistic task).
GENTLE = {"physics": "ideal", "agility": 1.0}
_F64 = torch.float64


def _pair(x, name: str) -> tuple[float, float]:
    t = tuple(float(v) for v in x)
    if len(t) != 2 or not all(math.isfinite(v) for v in t) or not t[0] <= t[1]:
        raise ValueError(f"WaypointsConfig.{name} must be an interval (lo, hi) with lo <= hi, got {x!r}")
    return t


@dataclass(frozen=True, kw_only=True)
class WaypointsConfig:
    """Every knob of ``SE3Waypoints-v0`` (override with ``dataclasses.replace`` or as keywords of
    ``gymnasium.make``).

    Attributes:
        n_waypoints: waypoints K of a random course [-].
        start: start position [m] (the vehicle starts hovering there, heading 0).
        leg: length range of a random course's legs [m]; altitude: its altitude range [m];
            max_turn: largest heading change per leg [rad]; max_bend: largest change of azimuth (horizontal
            direction) from leg to leg [rad] (None: any, reversals included; ``random_course``).
        pass_speed: speed through intermediate waypoints without given twists [m/s].
        length_unit: planning length unit [m] (``se3gym.envs.units``).
        agility: planning time unit 1 / agility [1/s]: speeds x agility, accelerations x agility^2,
            durations / agility (``PlanningUnits.agile``; 1 is the gentle regime). The default 3.5
            is where the shipped generator's plans start to ask more than the rotors give: with
            the zero residual under ``realistic`` about 3 in 10 courses end in a divergence
            (``docs/results/rl_eval.md``), which a residual policy can learn to avoid.
        reach_radius: a waypoint is reached when the segment ends this close to it [m].
        n_lookahead: upcoming waypoints in the observation [-].
        residual_scale_c: action 1 adds this to a free coefficient [planning twist units].
        residual_scale_tau: action 1 adds this to the raw duration tau [-].
        replan_fraction: replan from the flown state after this fraction of each segment (None: never).
        refine: Gauss-Newton refinement of the proposal's terminal pose (as ``Generator.plan``).
        plan_dt: sample step of the flat reference built from a plan [s].
        dt_control: control period of the simulator [s].
        divergence_bound: tracking error that counts as a crash [m].
        physics: the world flown in, a ``quad_sim.presets`` name: ``"ideal"`` (the gentle
            regression world), ``"realistic"`` (the default: drag, turbulence, mocap noise, latency,
            +-10 % parameters per reset) or ``"windy"``; with it the preset's controller
            (``quad_sim.controller_config``). An explicit ``disturbance`` argument replaces the
            preset's world. ``GENTLE`` holds the overrides of the old gentle, ideal task.
        max_steps_per_waypoint: the episode is truncated after this many steps per waypoint of
            its course (tries at each waypoint, on average) [-]; 64 steps for the default 4 waypoints.
        w_progress [1/m], w_waypoint [-], w_tracking [1/m], w_violation [-], w_time [1/s],
            w_crash [-]: reward weights (class docstring).
        violation_cap: the violation sum of one segment is capped here [-] (absurd plans would
            otherwise give rewards of -1e3 and more).
        tracking_cap: the RMS tracking error of one segment counts up to this [m] in the tracking
            term, for the same reason.
        tilt_limit: tilt of the planned thrust axis counted as a violation beyond this [rad].
        rate_limit: planned body rate counted as a violation beyond this [rad/s].
        obs_clip: observations are clipped to +-obs_clip.
        render_size: (width, height) of rgb_array frames [px].
    """

    n_waypoints: int = 4
    start: tuple[float, float, float] = (0.0, 0.0, 1.0)
    leg: tuple[float, float] = (0.35, 0.6)
    altitude: tuple[float, float] = (0.6, 1.4)
    max_turn: float = math.pi / 2
    max_bend: float | None = None
    pass_speed: float = 0.15
    length_unit: float = QUAD_LENGTH_UNIT
    agility: float = 3.5
    reach_radius: float = 0.1
    n_lookahead: int = 2
    residual_scale_c: float = 0.1
    residual_scale_tau: float = 0.3
    replan_fraction: float | None = None
    refine: bool = False
    plan_dt: float = 0.01
    dt_control: float = 0.002
    divergence_bound: float = 0.5
    physics: str = "realistic"
    max_steps_per_waypoint: int = 16
    w_progress: float = 2.0
    w_waypoint: float = 1.0
    w_tracking: float = 10.0
    w_violation: float = 1.0
    w_time: float = 0.2
    w_crash: float = 10.0
    violation_cap: float = 5.0
    tracking_cap: float = 0.5
    tilt_limit: float = 0.6
    rate_limit: float = 6.0
    obs_clip: float = 50.0
    render_size: tuple[int, int] = (320, 240)

    def __post_init__(self) -> None:
        if not isinstance(self.n_waypoints, int) or not 1 <= self.n_waypoints <= 64:
            raise ValueError(f"WaypointsConfig.n_waypoints must be an int in 1..64, got {self.n_waypoints!r}")
        if (isinstance(self.max_steps_per_waypoint, bool) or not isinstance(self.max_steps_per_waypoint, int)
                or self.max_steps_per_waypoint < 1):
            raise ValueError(f"WaypointsConfig.max_steps_per_waypoint must be an int >= 1, got "
                             f"{self.max_steps_per_waypoint!r}")
        from quad_sim.presets import PRESETS

        if self.physics not in PRESETS:
            raise ValueError(f"WaypointsConfig.physics must be one of {PRESETS}, got {self.physics!r}")
        if not isinstance(self.n_lookahead, int) or self.n_lookahead < 1:
            raise ValueError(f"WaypointsConfig.n_lookahead must be an int >= 1, got {self.n_lookahead!r}")
        object.__setattr__(self, "leg", _pair(self.leg, "leg"))
        object.__setattr__(self, "altitude", _pair(self.altitude, "altitude"))
        start = tuple(float(v) for v in self.start)
        if len(start) != 3 or not all(math.isfinite(v) for v in start):
            raise ValueError(f"WaypointsConfig.start must be 3 finite numbers [m], got {self.start!r}")
        object.__setattr__(self, "start", start)
        positive = ("pass_speed", "length_unit", "agility", "reach_radius", "plan_dt", "dt_control", "divergence_bound",
                    "tilt_limit", "rate_limit", "obs_clip", "max_turn", "violation_cap", "tracking_cap")
        for name in positive + ("residual_scale_c", "residual_scale_tau"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 or (v == 0 and name not in positive))):
                raise ValueError(f"WaypointsConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("w_progress", "w_waypoint", "w_tracking", "w_violation", "w_time", "w_crash"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"WaypointsConfig.{name} must be a finite weight >= 0, got {v!r}")
        if self.replan_fraction is not None and not 0.0 < self.replan_fraction < 1.0:
            raise ValueError(f"WaypointsConfig.replan_fraction must be in (0, 1) or None, got {self.replan_fraction!r}")
        try:  # a config whose random courses would make reset() raise is refused here
            check_random_course(self.start, self.leg, self.altitude, self.length_unit, self.max_bend)
        except ValueError as exc:
            raise ValueError(f"WaypointsConfig: {exc}") from None
        if len(self.render_size) != 2 or min(self.render_size) < 16:
            raise ValueError(f"WaypointsConfig.render_size must be (width, height) >= 16 px, got {self.render_size!r}")


def _clamp_rates(xi: torch.Tensor, bounds: tuple[float, float]) -> tuple[torch.Tensor, bool]:
    """Scale the angular and linear parts of (6,) ``xi`` radially into their bounds; (twist, whether
    it was clamped)."""
    out, clamped = xi.clone(), False
    for sl, b in ((slice(0, 3), bounds[0]), (slice(3, 6), bounds[1])):
        n = float(out[sl].norm())
        if n > b:
            out[sl] *= b / n
            clamped = True
    return out, clamped


class SE3WaypointsEnv(gym.Env):
    """Residual trajectory planning for a quadrotor flying a waypoint course.

    Each step is one segment: the generator proposes free coefficients ``c_f`` (6 x n_f) and a raw
    duration ``tau`` from the vehicle's state to the next waypoint; the action adds residuals; the
    completed plan is flown in MuJoCo by the geometric SE(3) controller (optionally replanned at
    ``replan_fraction`` of the segment: a new proposal from the flown state, the same residual
    added). A waypoint counts as reached when the segment ends within ``reach_radius``; otherwise
    the next step flies to it again. The episode is truncated after ``max_steps_per_waypoint * K``
    steps for a course of K waypoints. Randomness (the random course, sensor noise) is drawn from
    the env's ``np_random``: ``reset(seed=s)`` gives the same episode for the same ``s``.

    When the flown state's twist lies beyond the generator's limits, the next proposal starts from
    it clamped into them; ``info["clamped_twist"]`` says so. A course given in ``reset`` options
    whose twists exceed the limits is refused.

    | Action (Box [-1, 1], shape 6 n_f + 1) | residual                                       | unit          |
    |---------------------------------------|------------------------------------------------|---------------|
    | a[0 : 6 n_f] (row-major 6 x n_f)      | dc_f = residual_scale_c * a                     | planning twist|
    | a[-1]                                 | dtau = residual_scale_tau * a                   | -             |

    | Observation (float32, clipped to +-obs_clip) | meaning                                 | unit  |
    |----------------------------------------------|-----------------------------------------|-------|
    | 0:3    R^T e3                                 | world up in the body frame              | -     |
    | 3:6    R^T v                                  | body velocity                           | m/s   |
    | 6:9    omega                                  | body rates                              | rad/s |
    | 9      z                                      | altitude                                | m     |
    | 10     waypoints left / K                     | course progress                         | -     |
    | next 6 per look-ahead waypoint               | R^T (p_k - x) [m], cos, sin of its yaw relative to the body yaw, 1 if it exists (else 0 and zeros) | m, - |
    | next 7                                       | the last segment's end: R^T (x - x_plan) [m], R^T (v - v_plan) [m/s] (flown minus planned), its RMS tracking error [m]; zeros after reset | m, m/s, m |
    | last 6 n_f + 2                               | proposal c_f (row-major), tau, T = duration(tau) | planning units, -, s |

    | Reward term (each in ``info["reward_terms"]``) | value                                          |
    |-----------------------------------------------|------------------------------------------------|
    | progress                                      | w_progress * (distance to the target before - after) [m] |
    | waypoint                                      | w_waypoint if the target was reached           |
    | tracking                                      | -w_tracking * min(RMS tracking error of the segment, tracking_cap) [m] |
    | violation                                     | -w_violation * min(saturation share + margin deficits + tilt/rate excess, violation_cap) |
    | time                                          | -w_time * flown segment time [s]               |
    | crash                                         | -w_crash on a crash (terminates; ``info["crash_reason"]``) |

    Args:
        generator: ``"pretrained" | "stage1" | "stage2"``, a checkpoint path or a ``Generator``.
        config: :class:`WaypointsConfig`; keyword overrides of its fields go in ``**overrides``.
        render_mode: ``"rgb_array"`` (MuJoCo offscreen; needs ``MUJOCO_GL=egl`` or ``osmesa`` headless)
            or ``"rerun"`` (``render()`` writes the episode so far to ``rrd_path`` and returns it;
            right after ``reset`` the start state and the course). Headless, ``rgb_array`` picks the
            EGL backend when ``MUJOCO_GL`` is not set (``quad_sim``).
        rrd_path: where the Rerun mode writes [path].
        quad: the vehicle (default ``Quadrotor.crazyflie()``); disturbance: ``quad_sim.Disturbance``.

    ``reset(seed, options)`` options: ``"course"`` (a ``Course`` or a course dict, see
    ``se3gym.envs.course``) and/or ``"n_waypoints"`` (K of the random course).
    """

    metadata = {"render_modes": ["rgb_array", "rerun"], "render_fps": 30}

    def __init__(self, generator=None, config: WaypointsConfig | None = None, render_mode: str | None = None,
                 rrd_path: str | Path = "se3waypoints.rrd", quad: quad_sim.Quadrotor | None = None,
                 disturbance: quad_sim.Disturbance | None = None, **overrides) -> None:
        cfg = WaypointsConfig() if config is None else config
        if not isinstance(cfg, WaypointsConfig):
            raise ValueError(f"config must be a WaypointsConfig, got {type(cfg).__name__}")
        unknown = set(overrides) - {f.name for f in dataclasses.fields(WaypointsConfig)}
        if unknown:
            raise ValueError(f"unknown SE3Waypoints options {sorted(unknown)}")
        self.cfg = cfg = dataclasses.replace(cfg, **overrides) if overrides else cfg
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode, self.rrd_path = render_mode, Path(rrd_path)
        self.gen = resolve_generator(generator)
        self.units = PlanningUnits(length=cfg.length_unit, time=1.0 / cfg.agility)
        self.quad = quad_sim.Quadrotor.crazyflie() if quad is None else quad
        if disturbance is None:
            disturbance = quad_sim.preset(cfg.physics)
        controller = quad_sim.GeometricController(self.quad.params, quad_sim.controller_config(cfg.physics))
        self.sim = quad_sim.Simulator(self.quad, controller, disturbance=disturbance, dt_control=cfg.dt_control,
                                      divergence_bound=cfg.divergence_bound)
        p = self.quad.params
        self.W = self.units.metric(p.mass, p.inertia)[None]
        self.limits = self.gen.cfg.limits
        self.n_out = int(self.gen.cfg.network.n_out)
        n_act = 6 * self.n_out + 1
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self.obs_dim = 11 + 6 * cfg.n_lookahead + 7 + 6 * self.n_out + 2
        self.observation_space = spaces.Box(-cfg.obs_clip, cfg.obs_clip, shape=(self.obs_dim,), dtype=np.float32)
        self.course: Course | None = None
        self._logs: list = []

    # --- course and state ----------------------------------------------------------------------
    def _course_from_options(self, options: dict | None) -> Course:
        options = {} if options is None else options
        if not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict, got {type(options).__name__}")
        unknown = set(options) - {"course", "n_waypoints"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; expected 'course' and/or 'n_waypoints'")
        K = options.get("n_waypoints", self.cfg.n_waypoints)
        if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or not 1 <= int(K) <= 64:
            raise ValueError(f"reset option 'n_waypoints' must be an int in 1..64, got {K!r}")
        course = options.get("course")
        if course is None:
            c = self.cfg
            return random_course(int(K), seed=int(self.np_random.integers(2**31)), start=c.start, leg=c.leg,
                                 length_unit=c.length_unit, max_bend=c.max_bend,
                                 altitude=c.altitude, max_turn=c.max_turn)
        if isinstance(course, dict):
            course = Course.from_dict(course, source="reset option 'course'")
        if not isinstance(course, Course):
            raise ValueError(f"reset option 'course' must be a Course or a course dict, got {type(course).__name__}")
        try:
            check_twist_limits(course, self.limits, self.units)
        except ValueError as exc:
            raise ValueError(f"reset option 'course': {exc}") from None
        return course

    # --- the episode as processes -------------------------------------------------------------
    # reset and step are written as generators that yield what they need from the outside world:
    # ("propose", Boundary) for the generator's proposal, ("reference", (SI plan, start pose)) for
    # its flat reference and planned attitudes, and ("fly", FlatReference) for a flight.
    # The single env serves each request at once (_drive); the vector env
    # (se3gym.envs.vector) runs N of them in lock-step and serves their requests in batches (one
    # generator call, one BatchSimulator flight), so both share every line of the episode logic.
    def _serve(self, kind: str, payload):
        if kind == "propose":
            return propose(self.gen, payload, self.W, refine=self.cfg.refine)
        if kind == "fly":
            return self.sim.fly(payload)
        if kind == "reference":
            poly, g0 = payload
            return references_from_twists(poly.reshape(1), [g0], self.cfg.plan_dt, rotations=True)[0]
        raise AssertionError(kind)

    def _drive(self, proc):
        """Run a process to its end, serving its requests one by one (errors go back into it)."""
        try:
            kind, payload = next(proc)
            while True:
                try:
                    result, error = self._serve(kind, payload), None
                except ValueError as exc:
                    result, error = None, exc
                kind, payload = proc.send(result) if error is None else proc.throw(error)
        except StopIteration as stop:
            return stop.value

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return self._drive(self._reset_process(seed, options))

    def _reset_process(self, seed, options):
        super().reset(seed=seed)
        self.course = course = self._course_from_options(options)
        self._xiT, self._dxiT = pass_through_twists(course, self.cfg.pass_speed)
        self._goals = course.poses()
        g = course.start_pose()
        self.sim.reset(g[:3, 3], g[:3, :3], np.zeros(3), np.zeros(3), rng=self.np_random)
        self._target, self._dxi_plan, self._time, self._logs = 0, torch.zeros(6, dtype=_F64), 0.0, []
        self._steps, self._max_steps = 0, self.cfg.max_steps_per_waypoint * course.K
        self._last_error = (np.zeros(3), np.zeros(3), 0.0)  # flown minus planned at the last segment's end
        self._proposal = yield from self._propose()
        return self._obs(), self._info_reset()

    def _pose(self) -> np.ndarray:
        s = self.sim.state()
        g = np.eye(4)
        g[:3, :3], g[:3, 3] = s.R, s.position
        return g

    def _propose(self):
        """The generator's proposal from the current state to the target waypoint (a process step)."""
        s, k = self.sim.state(), self._target
        g0 = self._pose()
        u = self.units
        rel = u.pose_to_planning(torch.as_tensor(np.linalg.solve(g0, self._goals[k]), dtype=_F64))
        xi0 = u.twist_to_planning(torch.as_tensor(np.concatenate((s.omega_body, s.R.T @ s.v_world)), dtype=_F64))
        xiT = u.twist_to_planning(torch.as_tensor(self._xiT[k], dtype=_F64))
        dxiT = u.twist_to_planning(torch.as_tensor(self._dxiT[k], dtype=_F64), order=1)
        b0, b1 = self.limits.bounds(0), self.limits.bounds(1)
        parts = [_clamp_rates(xi0, b0), _clamp_rates(xiT, b0), _clamp_rates(self._dxi_plan, b1),
                 _clamp_rates(dxiT, b1)]
        self._clamped = any(c for _, c in parts)
        # unchecked here: the generator's propose checks the (batched) boundary, and a bad one
        # (a non-finite flown state) comes back as its ValueError
        bd = Boundary._trusted(torch.eye(4, dtype=_F64)[None], rel[None], *(x[None] for x, _ in parts))
        return (yield ("propose", bd))

    def _obs(self) -> np.ndarray:
        s, cfg = self.sim.state(), self.cfg
        R, x = s.R, s.position
        yaw_b = math.atan2(R[1, 0], R[0, 0])
        K = self.course.K
        parts = [R[2], R.T @ s.v_world, s.omega_body, [x[2], (K - self._target) / K]]
        for j in range(cfg.n_lookahead):
            k = self._target + j
            if k < K:
                dyaw = self.course.yaws[k] - yaw_b
                parts.append(np.concatenate((R.T @ (self.course.positions[k] - x), [math.cos(dyaw), math.sin(dyaw), 1.0])))
            else:
                parts.append(np.zeros(6))
        e_x, e_v, rms = self._last_error
        parts += [R.T @ e_x, R.T @ e_v, [rms]]
        p = self._proposal
        parts += [p.c[0].reshape(-1).numpy(), [float(p.tau[0]), float(self.units.time_from_planning(p.T[0]))]]
        obs = np.concatenate([np.asarray(q, dtype=float).reshape(-1) for q in parts])
        return np.clip(np.nan_to_num(obs, nan=0.0), -cfg.obs_clip, cfg.obs_clip).astype(np.float32)

    def _info_reset(self) -> dict:
        return {"waypoint": 0, "n_waypoints": self.course.K, "is_success": False, "clamped_twist": self._clamped}

    # --- one segment ---------------------------------------------------------------------------
    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=float)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or Inf at indices {np.nonzero(~np.isfinite(a))[0].tolist()}")
        if np.abs(a).max() > 1.0 + 1e-6:
            i = int(np.argmax(np.abs(a)))
            raise ValueError(f"action out of range [-1, 1]: a[{i}] = {a[i]:.6g}")
        return a

    def _fly(self, plan_poly):
        """Fly one planning-unit plan from the current pose (a process step); (logs, feasibility dicts)."""
        g0 = self._pose()
        poly_si = self.units.poly_from_planning(plan_poly)
        if not bool(torch.isfinite(poly_si.normalized).all()):
            raise ValueError("the plan has non-finite coefficients")
        ref, R_plan = yield ("reference", (poly_si, g0))
        feas = feasibility(ref, R_plan, self.quad.params)
        log = yield ("fly", ref)
        T_flown = self.units.time_to_planning(torch.tensor([log.t[-1] - log.t[0]], dtype=_F64))
        self._dxi_plan = plan_poly.twist(T_flown, order=1)[0].detach()  # planning units, as plan_poly
        return [log], [feas]

    def step(self, action):
        return self._drive(self._step_process(action))

    def _step_process(self, action):
        if self.course is None:
            raise RuntimeError("SE3WaypointsEnv.step() before reset()")
        if self.sim.crashed or self._target >= self.course.K or self._steps >= self._max_steps:
            raise RuntimeError("the episode is over; call reset()")
        a, cfg = self._check_action(action), self.cfg
        dc = torch.as_tensor(cfg.residual_scale_c * a[:-1].reshape(6, self.n_out), dtype=_F64)
        dtau = float(cfg.residual_scale_tau * a[-1])
        k = self._target
        clamped = self._clamped  # of the proposal this step flies
        self._steps += 1
        goal = self._goals[k][:3, 3]
        x_before = self.sim.state().position
        logs, feas, crash_reason = [], [], None
        try:
            poly = self._proposal.plan(dc, dtau)[0]
            if cfg.replan_fraction is not None:
                lg, fs = yield from self._fly(restrict(poly, cfg.replan_fraction))
                logs += lg
                feas += fs
                if not self.sim.crashed:
                    self._proposal = yield from self._propose()
                    clamped = clamped or self._clamped
                    poly = self._proposal.plan(dc, dtau)[0]
            if not self.sim.crashed:
                lg, fs = yield from self._fly(poly)
                logs += lg
                feas += fs
        except ValueError as exc:  # a plan the quadrotor cannot fly (singular, non-finite): a crash
            crash_reason = f"infeasible plan: {exc}"
        if self.sim.crashed:
            crash_reason = self.sim.crash_reason
        log = (logs[0] if len(logs) == 1 else concatenate_logs(logs)) if logs else None
        if log is not None:
            self._logs.append(log)
            if len(log):
                self._last_error = (log.position[-1] - log.ref_position[-1], log.velocity[-1] - log.ref_velocity[-1],
                                    float(min(log.rms_position_error, cfg.tracking_cap)))
        x_after = log.position[-1] if log is not None else x_before
        reached = crash_reason is None and float(np.linalg.norm(x_after - goal)) <= cfg.reach_radius
        terms, seg = self._reward_terms(x_before, x_after, goal, log, feas, reached, crash_reason)
        self._time += seg["segment_time"]
        if reached:
            self._target += 1
        done = self._target >= self.course.K
        if crash_reason is None and not done:
            try:
                self._proposal = yield from self._propose()
            except ValueError as exc:  # e.g. a state the generator cannot plan from: end, never raise
                crash_reason = f"no plan from this state: {exc}"
                terms["crash"] = -cfg.w_crash
        if crash_reason is not None:
            self.sim.crash_reason = self.sim.crash_reason or crash_reason
        terminated = done or crash_reason is not None
        truncated = not terminated and self._steps >= self._max_steps
        reward = float(sum(terms.values()))
        info = {"waypoint": self._target, "n_waypoints": self.course.K, "reached": reached,
                "crashed": crash_reason is not None, "crash_reason": crash_reason, "reward_terms": terms,
                "is_success": bool(done and crash_reason is None), "course_time": self._time,
                "clamped_twist": clamped, "steps": self._steps, "max_steps": self._max_steps, **seg}
        return self._obs(), reward, terminated, truncated, info

    def _reward_terms(self, x_before, x_after, goal, log, feas, reached, crash_reason):
        cfg = self.cfg
        d0, d1 = float(np.linalg.norm(x_before - goal)), float(np.linalg.norm(x_after - goal))
        if log is not None:
            dt_seg, rms, mx, sat = log.duration, log.rms_position_error, log.max_position_error, log.saturation_share
        else:
            dt_seg, rms, mx, sat = 0.0, 0.0, 0.0, 0.0
        f = {k: (max(d[k] for d in feas) if k in ("thrust_axis_alignment", "tilt", "max_rate")
                 else min(d[k] for d in feas)) for k in feas[0]} if feas else {}
        viol = sat
        if f:
            viol += (max(0.0, -f["thrust_margin"]) + max(0.0, -f["moment_margin"])
                     + max(0.0, f["tilt"] - cfg.tilt_limit) + max(0.0, f["max_rate"] / cfg.rate_limit - 1.0))
        viol = min(viol, cfg.violation_cap)
        terms = {"progress": cfg.w_progress * (d0 - d1), "waypoint": cfg.w_waypoint * float(reached),
                 "tracking": -cfg.w_tracking * min(rms, cfg.tracking_cap), "violation": -cfg.w_violation * viol,
                 "time": -cfg.w_time * dt_seg, "crash": -cfg.w_crash * float(crash_reason is not None)}
        seg = {"segment_time": dt_seg, "rms_tracking_error": rms, "max_tracking_error": mx,
               "saturation_share": sat, "violation": viol, "feasibility": f, "distance_to_target": d1}
        return terms, seg

    # --- rendering -----------------------------------------------------------------------------
    def render(self):
        if self.render_mode == "rgb_array":
            import mujoco

            if self.course is None:
                raise RuntimeError("SE3WaypointsEnv.render() before reset()")

            cam = mujoco.MjvCamera()
            cam.lookat[:] = self.sim.state().position
            cam.distance, cam.azimuth, cam.elevation = 1.6, 135.0, -30.0
            w, h = self.cfg.render_size
            path = None
            if self._target < self.course.K and not self.sim.crashed:  # the plan about to be flown
                with torch.no_grad():
                    poly = self.units.poly_from_planning(self._proposal.plan()[0])
                    path = (self._pose() @ poly.poses(64).numpy())[:, :3, 3]
            return self.sim.render(w, h, camera=cam, markers=self.course.positions[self._target:], path=path)
        if self.render_mode == "rerun":
            if self.course is None:
                raise RuntimeError("SE3WaypointsEnv.render() before reset()")
            log = concatenate_logs(self._logs) if self._logs else self.sim.state_log()
            return log.to_rerun(self.rrd_path, waypoints=self.course.positions)
        return None

    def close(self) -> None:
        self.sim.close()
