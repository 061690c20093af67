"""Planning units for the quadrotor: how an SI flight problem becomes a generator problem and back.

The generator was trained in *body units* (``metrics.sample(..., units="body")``): metrics divided by
the mass, lengths in body lengths, time in seconds. Its problems have relative translations in a
ball of radius 3 (``DataConfig.translation_scale``) and boundary data inside ``Limits`` (|v| <= 2,
|omega| <= 3 rad/s, |v_dot| <= 4, |omega_dot| <= 6 rad/s^2). For the Crazyflie we plan with the
length unit ``ell = QUAD_LENGTH_UNIT = 0.25 m``:

* the metric ``W_quad = diag(J, m I3)`` becomes ``change_length_unit(W_quad / m, ell) =
  diag(J / (m ell^2), I3)``, i.e. (12.0, 13.1, 21.5)e-3, inside the training range [6.25e-3, 0.1] of
  the rotational block (0.3 m gives (8.3, 9.1, 14.9)e-3; 0.5 m would fall below the range);
* a displacement of up to 0.75 m is up to 3 units (the training ball, ``course.MAX_SEGMENT``); the
  speed limit of 2 units/s is 0.5 m/s and 4 units/s^2 is 1 m/s^2: gentle flight for a vehicle with
  thrust-to-weight 3.6;
* angles are unchanged; with the default time unit tau0 = 1 s a twist ``(omega, v)`` [rad/s, m/s]
  is ``(omega, v / ell)`` in planning units, and so is every time derivative of it; poses keep R
  and divide d by ell.

The **time unit** tau0 (``PlanningUnits(time=tau0)``, or ``PlanningUnits.agile(a)`` with the agility
a = 1 / tau0) poses faster flights as the same planning problems: planning time t' = t / tau0, so a
twist's k-th derivative maps as ``xi'^(k) = tau0^(k+1) (omega^(k), v^(k) / ell)``, durations as
``T = tau0 T'``, the energy ``J_s`` (under the planning metric) as ``J_s = tau0^(1 - 2 s) J_s'`` and the
free-T objective's time weight as ``alpha_t = tau0^(-2 s) alpha_t'`` (so ``J_s + alpha_t T`` is the
planning objective times ``tau0^(1 - 2 s)``: the same optimum). Agility a reaches speeds a x 0.5
m/s, accelerations a^2 x 1 m/s^2 and body rates a x 3 rad/s (:meth:`PlanningUnits.envelope`).

``se3gym fly`` and ``SE3Waypoints-v0`` both plan through :class:`PlanningUnits`, so they pose the
generator the same problems.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from se3gym.geometry import metrics
from se3gym.trajectory import TwistPolynomial

__all__ = ["QUAD_LENGTH_UNIT", "REGIMES", "SEGMENT_UNITS", "SPRINT_LENGTH_UNIT", "PlanningUnits", "Regime", "regime"]

#: Length unit [m] of the quadrotor planning problems (the module docstring gives the choice).
QUAD_LENGTH_UNIT = 0.25
#: The sprint regime's length unit [m]: legs up to 1.5 m (W_quad's rotational block J / (m ell^2) is then
#: (3.0, 3.3, 5.4)e-3, below pretraining's range: the sprint fine-tuning adapts the generator to it).
SPRINT_LENGTH_UNIT = 0.5
#: Longest segment in planning lengths (the generator's training ball of relative translations).
SEGMENT_UNITS = 3.0


@dataclass(frozen=True, kw_only=True)
class PlanningUnits:
    """SI <-> planning-unit conversions (torch, any leading dims, dtype kept).

    Attributes:
        length: the planning length unit ell [m]; SI length = ell x planning length.
        time: the planning time unit tau0 [s]; SI time = tau0 x planning time (1: today's gentle
            regime; 1 / agility for faster flight).
    """

    length: float = QUAD_LENGTH_UNIT
    time: float = 1.0

    def __post_init__(self) -> None:
        for name, unit in (("length", "m"), ("time", "s")):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            if not (ok and math.isfinite(v) and v > 0):
                raise ValueError(f"PlanningUnits.{name} must be a finite number > 0 [{unit}], got {v!r}")

    @classmethod
    def agile(cls, agility: float, length: float = QUAD_LENGTH_UNIT) -> "PlanningUnits":
        """Units for flight ``agility`` times faster than the gentle regime (time unit 1 / agility)."""
        if not (isinstance(agility, (int, float)) and not isinstance(agility, bool) and math.isfinite(agility)
                and agility > 0):
            raise ValueError(f"agility must be a finite number > 0, got {agility!r}")
        return cls(length=length, time=1.0 / float(agility))

    @property
    def agility(self) -> float:
        return 1.0 / self.time

    def envelope(self, limits=None) -> dict[str, float]:
        """The SI envelope the generator's limits (``se3gym.problem.Limits``, default ``Limits()``)
        reach in these units: ``speed`` [m/s], ``acceleration`` [m/s^2], ``body_rate`` [rad/s],
        ``angular_acceleration`` [rad/s^2], ``segment`` (longest leg [m], 3 length units) and
        ``T_max`` [s]."""
        from se3gym.problem import Limits

        lim = Limits() if limits is None else limits
        (w0, v0), (w1, v1) = lim.bounds(0), lim.bounds(1)
        ell, tau = self.length, self.time
        return {"speed": v0 * ell / tau, "acceleration": v1 * ell / tau**2, "body_rate": w0 / tau,
                "angular_acceleration": w1 / tau**2, "segment": SEGMENT_UNITS * ell, "T_max": lim.T_max * tau}

    # --- metric --------------------------------------------------------------------------------
    def metric(self, mass: float, inertia, dtype: torch.dtype = torch.float64) -> Tensor:
        """(6, 6) quadrotor metric ``W_quad = diag(J, m I3)`` in planning units,
        ``change_length_unit(W_quad / m, ell) = diag(J / (m ell^2), I3)``.

        Args:
            mass: [kg]. inertia: (3,) principal moments [kg m^2].
        """
        J = torch.as_tensor(inertia, dtype=dtype).reshape(-1)
        if J.shape != (3,) or not bool(torch.isfinite(J).all() and (J > 0).all()):
            raise ValueError(f"inertia must be 3 finite positive principal moments [kg m^2], got {inertia}")
        if not (isinstance(mass, (int, float)) and math.isfinite(mass) and mass > 0):
            raise ValueError(f"mass must be a finite positive number [kg], got {mass!r}")
        W = torch.diag(torch.cat((J, torch.full((3,), float(mass), dtype=dtype))))
        return metrics.change_length_unit(W / mass, self.length)

    # --- poses, twists, polynomials ------------------------------------------------------------
    def pose_to_planning(self, g: Tensor) -> Tensor:
        """(..., 4, 4) SI pose [m] -> planning units (translation / ell)."""
        out = g.clone()
        out[..., :3, 3] = g[..., :3, 3] / self.length
        return out

    def pose_from_planning(self, g: Tensor) -> Tensor:
        """(..., 4, 4) planning pose -> SI (translation x ell)."""
        out = g.clone()
        out[..., :3, 3] = g[..., :3, 3] * self.length
        return out

    def twist_to_planning(self, xi: Tensor, order: int = 0) -> Tensor:
        """(..., 6) SI twist (``order`` 0) or its ``order``-th time derivative [rad/s^(k+1), m/s^(k+1)]
        -> planning units: ``tau0^(k+1) (omega, v / ell)``."""
        k = self._order(order)
        out = xi * self.time ** (k + 1)
        out[..., 3:] = out[..., 3:] / self.length
        return out

    def twist_from_planning(self, xi: Tensor, order: int = 0) -> Tensor:
        """(..., 6) planning twist (or its ``order``-th derivative) -> SI, the inverse of
        :meth:`twist_to_planning`."""
        k = self._order(order)
        out = xi / self.time ** (k + 1)
        out[..., 3:] = out[..., 3:] * self.length
        return out

    @staticmethod
    def _order(order) -> int:
        if isinstance(order, bool) or not isinstance(order, int) or order < 0:
            raise ValueError(f"order must be an int >= 0, got {order!r}")
        return order

    def time_to_planning(self, t):
        """SI time or duration [s] -> planning time (t / tau0)."""
        return t / self.time

    def time_from_planning(self, t):
        """Planning time -> SI [s] (t x tau0)."""
        return t * self.time

    def energy_from_planning(self, J, s: int):
        """``J_s`` of a planning-unit plan (planning metric) -> the SI plan's, ``tau0^(1 - 2 s) J'``."""
        return J * self.time ** (1 - 2 * s)

    def alpha_t_from_planning(self, alpha_t: float, s: int) -> float:
        """The free-T objective's time weight in SI time for a planning weight ``alpha_t``."""
        return alpha_t * self.time ** (-2 * s)

    def _poly(self, poly: TwistPolynomial, angular: float, linear: float, T_factor: float) -> TwistPolynomial:
        a = poly.normalized
        s = torch.full((6, 1), angular, dtype=a.dtype, device=a.device)
        s[3:] = linear
        return TwistPolynomial.from_normalized(a * s, poly.T * T_factor)

    def poly_to_planning(self, poly: TwistPolynomial) -> TwistPolynomial:
        """An SI twist polynomial in planning units (rows x tau0, linear rows / ell, duration / tau0)."""
        return self._poly(poly, self.time, self.time / self.length, 1.0 / self.time)

    def poly_from_planning(self, poly: TwistPolynomial) -> TwistPolynomial:
        """A planning-unit twist polynomial in SI (rows / tau0, linear rows x ell, duration x tau0);
        its poses from I are the planning poses with translations x ell."""
        return self._poly(poly, 1.0 / self.time, self.length / self.time, self.time)


@dataclass(frozen=True, kw_only=True)
class Regime:
    """A flight regime: the planning units, the random courses and the shipped model made for them.

    Attributes:
        name: the regime's name (``se3gym fly --regime``).
        agility: planning time unit 1 / agility (:meth:`PlanningUnits.agile`).
        length_unit: planning length unit [m].
        leg: leg lengths of its random courses [m] (at most ``SEGMENT_UNITS`` length units).
        pass_speed: speed through intermediate waypoints [m/s] at ``agility`` (it scales with the agility:
            :meth:`pass_speed_at`).
        checkpoint: the shipped generator fine-tuned for it (``se3gym.envs.segment.CHECKPOINTS``).
        max_bend: largest turn of a random course's azimuth (horizontal direction) from leg to leg
            [rad]; elevation changes come on top (None: any azimuth,
            reversals included; ``se3gym.envs.course.random_course``).
        smooth: fly a course's poly4d fit (``CoursePlan.reference(smooth=True)``), as the vehicle
            would fly an upload, instead of the segments as planned: at the sprint regime's speeds the
            step in body rate where segments meet saturates the rotors.
        waypoint_attitude: how ``se3gym fly`` passes intermediate waypoints by default
            (``se3gym.envs.course.WAYPOINT_ATTITUDES``: ``"level"``, or ``"thrust"``, tilted into the turn).
        align: ``se3gym fly`` plans with thrust-aligned plans by default (``finetune.aligned``) instead of
            the exact-pose refinement.
    """

    name: str
    agility: float
    length_unit: float
    leg: tuple[float, float]
    pass_speed: float
    checkpoint: str
    max_bend: float | None = None
    smooth: bool = False
    waypoint_attitude: str = "level"
    align: bool = False

    def units(self, agility: float | None = None) -> PlanningUnits:
        """The planning units at ``agility`` (None: the regime's)."""
        return PlanningUnits.agile(self.agility if agility is None else agility, length=self.length_unit)

    def pass_speed_at(self, agility: float | None = None) -> float:
        """The pass-through speed [m/s] at ``agility`` (the same planning-unit speed as at the regime's)."""
        return self.pass_speed * (1.0 if agility is None else agility / self.agility)

    def env_config(self) -> dict:
        """The ``SE3Waypoints-v0`` settings of this regime (keywords of ``gymnasium.make``)."""
        return {"agility": self.agility, "length_unit": self.length_unit, "leg": self.leg,
                "pass_speed": self.pass_speed, "generator": self.checkpoint, "max_bend": self.max_bend}

    def course(self, K: int, seed: int = 0, **kw):
        """A seeded random course of ``K`` waypoints with this regime's legs, bends and length unit."""
        from se3gym.envs.course import random_course

        return random_course(K, seed=seed, leg=self.leg, length_unit=self.length_unit, max_bend=self.max_bend, **kw)


#: The shipped flight regimes. ``gentle``: today's first regime (<= 0.5 m/s, 1 m/s^2); ``agile``: the
#: same courses 3.5x faster; ``sprint``: racing courses (legs of 1-1.5 m whose azimuth turns by at most
#: 60 deg from leg to leg, 1.68 m/s through the waypoints, tilted into the turn) at agility 4.2 with a 0.5 m
#: length unit, planned thrust-aligned (the 1.6 m/s at agility 4 of the models' first evaluation, 5 % faster:
#: the setting where the issue's mean course speed of 1.5 m/s is reached).
REGIMES = {
    "gentle": Regime(name="gentle", agility=1.0, length_unit=QUAD_LENGTH_UNIT, leg=(0.35, 0.6), pass_speed=0.15,
                     checkpoint="stage2"),
    "agile": Regime(name="agile", agility=3.5, length_unit=QUAD_LENGTH_UNIT, leg=(0.35, 0.6), pass_speed=0.525,
                    checkpoint="agile"),
    "sprint": Regime(name="sprint", agility=4.2, length_unit=SPRINT_LENGTH_UNIT, leg=(1.0, 1.5), pass_speed=1.68,
                     checkpoint="sprint", max_bend=math.pi / 3, smooth=True, waypoint_attitude="thrust", align=True),
}


def regime(name: str) -> Regime:
    """The shipped regime ``name``; ``ValueError`` names the known ones."""
    if name not in REGIMES:
        raise ValueError(f"unknown flight regime {name!r}; known: {', '.join(REGIMES)}")
    return REGIMES[name]
