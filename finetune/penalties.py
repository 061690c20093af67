"""Quadrotor feasibility terms of stage 2 (paper, "Model Adaptation for Quadrotor Deployment"), torch.

Along a plan (an SI ``TwistPolynomial`` from I, body twist ``xi = (omega, v)``) started at world
attitude ``R0``, at the collocation times ``t_k = k T / M`` (k = 0..M) with poses from the plan's own
Magnus-4 integration (world attitude ``R = R0 R_rel(t)``):

* world acceleration ``a = R (v_dot + omega x v)`` (body coordinates ``a_b = v_dot + omega x v``);
* desired force ``F = m (a + g e3)``, in body coordinates ``F_b = m (a_b + g R^T e3)``;
* thrust-axis alignment: a quadrotor pushes along its body z axis, so the part of F off that axis,
  ``F - (F . b3) b3`` (body: the x, y components of ``F_b``), is the mismatch;
  ``c_align = mean_k |F_b,xy|^2 / (m g)^2``; the reported error is the angle between b3 and F;
* collective thrust ``f = m |a + g e3|`` within ``[thrust_min, thrust_max]``;
* angular rate ``|omega| <= omega_max``; tilt ``angle(R e3, e3) <= tilt_max`` (as
  ``e3 . R e3 >= cos tilt_max``); moments ``tau = J omega_dot + omega x J omega`` within
  ``|tau_i| <= moment_max_i`` per body axis;
* body-rate alignment: the body rates a quadrotor flying the plan's translation needs follow from
  its jerk (flatness: ``omega_x = -m j_b,y / f``, ``omega_y = m j_b,x / f`` with the body jerk
  ``j_b = R^T j = a_b' + omega x a_b``, ``a_b' = v'' + omega' x v + omega x v'`` and ``f = F_b,z``);
  ``c_align_rate = mean_k |omega_xy - omega_flat,xy|^2 / omega_max^2`` (the rate form of the
  alignment), and the same at the two ends only, ``c_end_rate`` (mean over k in {0, M}). The plan's own
  rates at the ends are its boundary twist's, which consecutive segments share; where each segment's
  translation asks for those rates too, segments meet without a step in the body rate the controller
  is asked for (the jerk, a free coefficient of each segment, would otherwise jump there: at 1.5 m/s
  through the waypoints nine tenths of the rotor saturation came within 0.3 s after such a junction);
* rotor thrusts ``f_rot = mixer^-1 (f, tau)`` (what the four rotors must give for that collective
  thrust and those moments) within ``[rotor_min, rotor_max]``: the collective and moment bounds can
  each hold while one rotor saturates (a large yaw or roll moment at high collective thrust).

Each ``c_i`` is ``mean_k`` of squared ReLU excesses (normalized to be dimensionless), so it is zero
exactly when the constraint holds at every collocation point and positive otherwise; stage 2 puts
them into the same augmented Lagrangian as the generator's pose/dyn terms. ``desired_force`` and
``body_moments`` are the torch twins of the formulas in ``quad_sim.flatness.flat_to_state`` (a test
checks parity).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from quad_sim.model import GRAVITY
from se3gym._checks import check_tensor
from se3gym.trajectory import TwistPolynomial

QUAD_TERMS = ("align", "rate", "tilt", "thrust", "moment", "rotor", "align_rate", "end_rate")


@dataclass(frozen=True, kw_only=True)
class QuadLimits:
    """Quadrotor limits of the stage-2 penalties (SI).

    Attributes:
        mass: [kg]. inertia: principal moments (3,) [kg m^2].
        omega_max: body-rate bound |omega| [rad/s].
        tilt_max: largest angle between body z and world z [rad].
        thrust_min, thrust_max: collective-thrust bounds [N].
        moment_max: per-axis moment bounds (3,) [N m].
        gravity: [m/s^2].
        rotor_min, rotor_max: per-rotor thrust bounds [N].
        mixer_inv: (4, 4) rotor thrusts of (collective thrust, moments) (``QuadParams.mixer_inv``),
            as nested tuples; None: no rotor term (it is 0).
    """

    mass: float
    inertia: tuple[float, float, float]
    omega_max: float = 3.0
    tilt_max: float = math.radians(30.0)
    thrust_min: float = 0.0
    thrust_max: float = 1.0
    moment_max: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gravity: float = GRAVITY
    rotor_min: float = 0.0
    rotor_max: float = 1.0
    mixer_inv: tuple | None = None

    def __post_init__(self) -> None:
        for name in ("mass", "omega_max", "tilt_max", "thrust_max", "gravity"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"QuadLimits.{name} must be a finite number > 0, got {v!r}")
        if not 0 <= self.thrust_min < self.thrust_max:
            raise ValueError(f"QuadLimits needs 0 <= thrust_min < thrust_max, got {self.thrust_min}, {self.thrust_max}")
        if self.tilt_max >= math.pi / 2:
            raise ValueError(f"QuadLimits.tilt_max must be < pi/2, got {self.tilt_max}")
        for name in ("inertia", "moment_max"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not all(math.isfinite(x) and x > 0 for x in v):
                raise ValueError(f"QuadLimits.{name} must be 3 finite numbers > 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if not (math.isfinite(self.rotor_max) and 0 <= self.rotor_min < self.rotor_max):
            raise ValueError(f"QuadLimits needs 0 <= rotor_min < rotor_max, got {self.rotor_min}, {self.rotor_max}")
        if self.mixer_inv is not None:
            m = np.asarray(self.mixer_inv, dtype=float)
            if m.shape != (4, 4) or not np.all(np.isfinite(m)):
                raise ValueError(f"QuadLimits.mixer_inv must be a finite 4x4 matrix, got shape {m.shape}")
            object.__setattr__(self, "mixer_inv", tuple(tuple(float(x) for x in row) for row in m))

    @classmethod
    def from_params(cls, params, *, omega_max: float = 3.0, tilt_max_deg: float = 30.0,
                    thrust_min_weight: float = 0.3, thrust_margin: float = 0.8,
                    moment_margin: float = 0.5, rotor_margin: float = 0.9) -> "QuadLimits":
        """Limits from ``quad_sim.QuadParams``: thrust within ``[thrust_min_weight m g,
        thrust_margin * 4 * rotor thrust_max]``; each moment bound is ``moment_margin`` times the
        largest moment the mixer makes about that axis with rotor thrusts in ``[0, thrust_max]``
        around the mid thrust (``sum_r |mixer[axis, r]| thrust_max / 2``), leaving headroom for the
        controller; each rotor's thrust within ``[rotor thrust_min, rotor_margin * thrust_max]``."""
        mg = params.mass * params.gravity
        f_hi = thrust_margin * 4.0 * params.thrust_max
        mix = np.abs(np.asarray(params.mixer)[1:])  # (3, 4): rotor thrusts -> moments
        tau = moment_margin * mix.sum(-1) * params.thrust_max / 2.0
        return cls(mass=float(params.mass), inertia=tuple(float(j) for j in params.inertia), omega_max=omega_max,
                   tilt_max=math.radians(tilt_max_deg), thrust_min=thrust_min_weight * mg, thrust_max=f_hi,
                   moment_max=tuple(float(t) for t in tau), gravity=float(params.gravity),
                   rotor_min=float(params.thrust_min), rotor_max=rotor_margin * float(params.thrust_max),
                   mixer_inv=tuple(map(tuple, np.asarray(params.mixer_inv, dtype=float))))

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def feasible_np(self, st) -> np.ndarray:
        """(N,) bool: a ``quad_sim.flatness.FlatState`` batch (N, P, ...) inside every limit at
        every sample (thrust, rate, tilt, moments; alignment holds by flatness)."""
        ok = (st.thrust >= self.thrust_min) & (st.thrust <= self.thrust_max)
        ok &= np.linalg.norm(st.omega, axis=-1) <= self.omega_max
        ok &= st.R[..., 2, 2] >= math.cos(self.tilt_max)
        ok &= np.all(np.abs(st.moment) <= np.asarray(self.moment_max), axis=-1)
        return ok.all(-1)


def desired_force(a_world: Tensor, mass: float, gravity: float = GRAVITY) -> Tensor:
    """(..., 3) world acceleration [m/s^2] -> desired force ``m (a + g e3)`` [N] (flat_to_state's ``force``)."""
    check_tensor(a_world, "a_world", (3,))
    e3 = torch.zeros(3, dtype=a_world.dtype, device=a_world.device)
    e3[2] = gravity
    return mass * (a_world + e3)


def body_moments(omega: Tensor, omega_dot: Tensor, inertia) -> Tensor:
    """(..., 3) body rate [rad/s] and its derivative [rad/s^2] -> moments ``J omega_dot + omega x J omega`` [N m]
    (principal inertia (3,) [kg m^2]; flat_to_state's ``moment``)."""
    check_tensor(omega, "omega", (3,))
    check_tensor(omega_dot, "omega_dot", (3,))
    J = torch.as_tensor(inertia, dtype=omega.dtype, device=omega.device)
    return J * omega_dot + torch.linalg.cross(omega, J * omega)


@dataclass
class QuadState:
    """Quadrotor quantities along a plan at the collocation points (each (..., M+1, ...)).

    ``R`` world attitude (3, 3); ``omega``, ``omega_dot`` body rate [rad/s], [rad/s^2];
    ``a_world`` [m/s^2]; ``F_body`` desired force in body coordinates [N]; ``thrust`` ``|F|`` [N];
    ``moment`` [N m]; ``jerk_body`` the translation's jerk in body coordinates [m/s^3] (None: not
    computed, the body-rate terms are then 0).
    """

    R: Tensor
    omega: Tensor
    omega_dot: Tensor
    a_world: Tensor
    F_body: Tensor
    thrust: Tensor
    moment: Tensor
    jerk_body: Tensor | None = None


def quad_state(plan: TwistPolynomial, R0: Tensor, limits: QuadLimits, points: int = 32) -> QuadState:
    """The quantities of the module docstring along an SI ``plan`` (batch ``...``) from attitude ``R0``
    (..., 3, 3), at ``t_k = k T / points``, k = 0..points."""
    if not isinstance(plan, TwistPolynomial):
        raise ValueError(f"plan must be a TwistPolynomial, got {type(plan).__name__}")
    check_tensor(R0, "R0", (3, 3))
    if not isinstance(points, int) or points < 1:
        raise ValueError(f"points must be an int >= 1, got {points!r}")
    tau = torch.arange(points + 1, dtype=plan.dtype, device=plan.device) / points
    xi = plan.twist(tau=tau, order=0)  # (..., P, 6)
    xid = plan.twist(tau=tau, order=1)
    xidd = plan.twist(tau=tau, order=2)
    R = R0[..., None, :, :] @ plan.poses(points)[..., :3, :3]  # (..., P, 3, 3)
    omega, v = xi[..., :3], xi[..., 3:]
    cross = torch.linalg.cross
    a_body = xid[..., 3:] + cross(omega, v)
    a_body_dot = xidd[..., 3:] + cross(xid[..., :3], v) + cross(omega, xid[..., 3:])
    jerk_body = a_body_dot + cross(omega, a_body)
    a_world = (R @ a_body[..., None])[..., 0]
    F_world = desired_force(a_world, limits.mass, limits.gravity)
    F_body = (R.transpose(-1, -2) @ F_world[..., None])[..., 0]
    return QuadState(R=R, omega=omega, omega_dot=xid[..., :3], a_world=a_world, F_body=F_body,
                     thrust=F_world.norm(dim=-1), moment=body_moments(omega, xid[..., :3], limits.inertia),
                     jerk_body=jerk_body)


def _sq(x: Tensor) -> Tensor:
    return torch.relu(x).square()


def rotor_thrusts(st: QuadState, limits: QuadLimits) -> Tensor:
    """(..., M+1, 4) rotor thrusts [N] for the plan's collective thrust and moments (needs ``mixer_inv``)."""
    A = torch.as_tensor(limits.mixer_inv, dtype=st.moment.dtype, device=st.moment.device)
    u = torch.cat((st.thrust[..., None], st.moment), -1)
    return u @ A.T


def quad_terms(st: QuadState, limits: QuadLimits) -> dict[str, Tensor]:
    """Per-problem penalties ``c_align, c_rate, c_tilt, c_thrust, c_moment, c_rotor`` (each (...), >= 0)
    of :func:`quad_state` output (module docstring); zero iff the constraint holds at every point
    (``c_rotor`` is 0 without ``limits.mixer_inv``)."""
    mg = limits.mass * limits.gravity
    cos_max = math.cos(limits.tilt_max)
    m_max = torch.as_tensor(limits.moment_max, dtype=st.moment.dtype, device=st.moment.device)
    return {
        "align": (st.F_body[..., :2].square().sum(-1) / mg**2).mean(-1),
        "rate": _sq(st.omega.norm(dim=-1) / limits.omega_max - 1.0).mean(-1),
        "tilt": _sq((cos_max - st.R[..., 2, 2]) / (1.0 - cos_max)).mean(-1),
        "thrust": (_sq(st.thrust / limits.thrust_max - 1.0) + _sq((limits.thrust_min - st.thrust) / mg)).mean(-1),
        "moment": _sq(st.moment.abs() / m_max - 1.0).sum(-1).mean(-1),
        "rotor": _rotor_term(st, limits),
        "align_rate": _rate_term(st, limits, ends=False),
        "end_rate": _rate_term(st, limits, ends=True),
    }


def flat_body_rates(st: QuadState, limits: QuadLimits) -> Tensor:
    """(..., M+1, 2) the body rates (omega_x, omega_y) [rad/s] the translation's jerk asks of a
    quadrotor at the plan's attitude (module docstring); the collective thrust ``F_b,z`` is clamped at
    0.1 m g from below (a free fall has no defined rate)."""
    f = st.F_body[..., 2].clamp_min(0.1 * limits.mass * limits.gravity)
    j = st.jerk_body
    return torch.stack((-limits.mass * j[..., 1] / f, limits.mass * j[..., 0] / f), -1)


def _rate_term(st: QuadState, limits: QuadLimits, ends: bool) -> Tensor:
    if st.jerk_body is None:
        return torch.zeros_like(st.thrust[..., 0])
    d = st.omega[..., :2] - flat_body_rates(st, limits)
    if ends:
        d = d[..., [0, -1], :]
    return (d.square().sum(-1) / limits.omega_max**2).mean(-1)


def _rotor_term(st: QuadState, limits: QuadLimits) -> Tensor:
    if limits.mixer_inv is None:
        return torch.zeros_like(st.thrust[..., 0])
    f = rotor_thrusts(st, limits) / limits.rotor_max
    lo = limits.rotor_min / limits.rotor_max
    return (_sq(f - 1.0) + _sq(lo - f)).sum(-1).mean(-1)


def alignment_angle(st: QuadState) -> Tensor:
    """(..., M+1) angle [rad] between the body z axis and the desired force."""
    return torch.atan2(st.F_body[..., :2].norm(dim=-1), st.F_body[..., 2])


def anchor(plan: TwistPolynomial, ref: TwistPolynomial, W: Tensor, points: int = 16) -> Tensor:
    """(...) anchor term: ``mean_k |xi(t_k) - xi_ref(t_k')|_W^2 + ((T - T_ref) / T_ref)^2`` at equal
    normalised times ``k / points`` (k = 0..points), W (..., 6, 6) or (6, 6) [planning units]; zero iff
    the twists agree at those times and the durations agree."""
    check_tensor(W, "W", (6, 6))
    tau = torch.arange(points + 1, dtype=plan.dtype, device=plan.device) / points
    d = plan.twist(tau=tau) - ref.twist(tau=tau)
    Wd = torch.einsum("...ij,...pj->...pi", W, d)
    return (Wd * d).sum(-1).mean(-1) + ((plan.T - ref.T) / ref.T).square()
