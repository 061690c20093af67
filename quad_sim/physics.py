"""Flight physics beyond the rigid body: aerodynamics, wind, and per-reset domain randomisation.

Aerodynamics (:class:`Aero`, :func:`aero_wrench`), for each rotor i at ``r_i`` (body frame, rotor
plane z = 0) turning at ``Omega_i``, with the local airspeed ``v_i = R^T (v - w) + omega x r_i``:

- rotor drag (H-force) ``H_i = -Omega_i diag(k_d, k_d, k_z) v_i``;
- translational lift ``L_i = k_h |v_i,xy|^2 e3`` (more thrust in edgewise flow);
- parasitic frame drag ``F_p = -c_D (x) |v_b| v_b`` with ``v_b = R^T (v - w)``;

applied as one wrench at the centre of mass (forces, and the moments ``sum r_i x (H_i + L_i)``).
The coefficients are the Crazyflie 2.1 Brushless's as RotorPy's parameter set gives them (k_d =
5.09e-6 kg/rad, k_z = 1.19e-5 kg/rad, k_h = 1.11e-3 kg/m; from Grafe et al. 2026, "How to Model Your
Crazyflie Brushless", and Folk 2026, "Real Time Local Wind Inference for Robust Autonomous
Navigation", with propeller guards). That set has no parasitic drag; ours (1.8e-3, 1.8e-3, 6e-3)
N/(m/s)^2 is an *estimate* from the frame's areas (0.5 rho C_D A, C_D = 1, A = 3e-3 m^2 edgewise and
1e-2 m^2 from above), not an identified figure.

Wind (:class:`Wind`) is a world-frame air velocity: a mean, Dryden turbulence (:class:`Turbulence`,
the MIL-F-8785C shaping filters with intensities sigma and length scales L at the frozen-field
airspeed V; exact discretisation, seeded) and discrete 1-cosine gusts (:class:`Gusts`, Poisson
onsets). :class:`WindProcess` draws it step by step from a numpy ``Generator``.

Domain randomisation (:class:`Randomization`): relative ranges for mass, inertia, thrust and moment
coefficients, motor time constant, drag coefficients, and a mean-wind radius, drawn at every reset.

The presets (``ideal``, ``realistic``, ``windy``) that bundle these with sensing (noise, latency)
live in :mod:`quad_sim.presets`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg import expm, solve_continuous_lyapunov

from quad_sim._loop import kernel

__all__ = ["Aero", "Gusts", "Randomization", "Turbulence", "Wind", "WindProcess", "aero_wrench", "aero_wrench_batch",
           "dryden_psd"]


def _triple(v, name: str, *, positive: bool = False) -> tuple[float, float, float]:
    a = np.broadcast_to(np.asarray(v, dtype=float), (3,))
    if not np.all(np.isfinite(a)) or np.any(a < 0) or (positive and np.any(a <= 0)):
        raise ValueError(f"{name} must be {'> 0' if positive else '>= 0'} and finite (a number or three), got {v}")
    return tuple(float(x) for x in a)


@dataclass(frozen=True, kw_only=True)
class Aero:
    """Aerodynamic coefficients (module docstring; zero switches a term off).

    Attributes:
        k_d: in-plane rotor drag [kg/rad] (N per rad/s per m/s).
        k_z: axial (induced inflow) rotor drag [kg/rad].
        k_h: translational lift [kg/m] (N per (m/s)^2).
        c_D: parasitic drag per body axis [N/(m/s)^2].
    """

    k_d: float = 5.09e-6
    k_z: float = 1.19e-5
    k_h: float = 1.11e-3
    c_D: float | tuple[float, float, float] = (1.8e-3, 1.8e-3, 6.0e-3)

    def __post_init__(self) -> None:
        for name in ("k_d", "k_z", "k_h"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"Aero.{name} must be a finite number >= 0, got {v!r}")
        object.__setattr__(self, "c_D", _triple(self.c_D, "Aero.c_D"))

    def scaled(self, rotor: float, frame: float) -> "Aero":
        """The same model with the rotor terms x ``rotor`` and the frame drag x ``frame``."""
        return Aero(k_d=self.k_d * rotor, k_z=self.k_z * rotor, k_h=self.k_h * rotor,
                    c_D=tuple(c * frame for c in self.c_D))


def aero_wrench(aero: Aero, R: np.ndarray, v_world: np.ndarray, omega_body: np.ndarray, wind_world: np.ndarray,
                rotor_speeds: np.ndarray, rotor_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The aerodynamic force and moment on the vehicle, both in the body frame.

    Args:
        aero: the coefficients. R: (3, 3) body to world. v_world: (3,) [m/s]. omega_body: (3,)
        [rad/s]. wind_world: (3,) air velocity [m/s]. rotor_speeds: (4,) [rad/s] (>= 0).
        rotor_xy: (4, 2) rotor positions in the body frame [m].

    Returns:
        ``(F_body (3,) [N], M_body (3,) [N m])`` about the centre of mass.
    """
    F, M = aero_wrench_batch(aero, np.asarray(R, dtype=float)[None], np.asarray(v_world, dtype=float)[None],
                             np.asarray(omega_body, dtype=float)[None], np.asarray(wind_world, dtype=float)[None],
                             np.asarray(rotor_speeds, dtype=float)[None], rotor_xy)
    return F[0], M[0]


def aero_wrench_batch(aero, R, v_world, omega_body, wind_world, rotor_speeds, rotor_xy):
    """:func:`aero_wrench` for N vehicles: R (N, 3, 3), v_world, omega_body, wind_world (N, 3),
    rotor_speeds (N, 4); ``aero`` one :class:`Aero` or a sequence of N. Returns (N, 3), (N, 3)."""
    if isinstance(aero, Aero):
        k_d, k_z, k_h, c_D = aero.k_d, aero.k_z, aero.k_h, np.asarray(aero.c_D)
    else:  # one model per vehicle (randomised drag): the coefficients as (N, 1) and (N, 3) columns
        k_d, k_z, k_h = (np.array([getattr(a, n) for a in aero])[:, None] for n in ("k_d", "k_z", "k_h"))
        c_D = np.array([a.c_D for a in aero])
    v_b = np.einsum("nji,nj->ni", R, np.asarray(v_world, dtype=float) - np.asarray(wind_world, dtype=float))
    om = np.asarray(omega_body, dtype=float)
    rx, ry = np.asarray(rotor_xy, dtype=float).T  # (4,) each; the rotor plane is z = 0
    # hub airspeeds v_i = v_b + omega x r_i, written out for r_i = (rx, ry, 0): (N, 4) components
    vx = v_b[:, :1] - om[:, 2:] * ry
    vy = v_b[:, 1:2] + om[:, 2:] * rx
    vz = v_b[:, 2:] + om[:, :1] * ry - om[:, 1:2] * rx
    W = np.abs(np.asarray(rotor_speeds, dtype=float))
    Fx, Fy = -W * k_d * vx, -W * k_d * vy
    Fz = -W * k_z * vz + k_h * (vx * vx + vy * vy)
    F = np.stack((Fx.sum(1), Fy.sum(1), Fz.sum(1)), 1) - c_D * np.linalg.norm(v_b, axis=1, keepdims=True) * v_b
    M = np.stack(((ry * Fz).sum(1), -(rx * Fz).sum(1), (rx * Fy - ry * Fx).sum(1)), 1)  # sum_i r_i x F_i
    return F, M


@dataclass(frozen=True, kw_only=True)
class Turbulence:
    """Dryden turbulence (MIL-F-8785C forms) of the air velocity, per world axis (x, y longitudinal-
    and lateral-like, z vertical).

    Attributes:
        sigma: intensities [m/s] (the standard deviations of the three components).
        length: length scales L [m].
        airspeed: the frozen-field speed V [m/s] that turns lengths into times (T = L / V).
    """

    sigma: float | tuple[float, float, float] = (0.2, 0.2, 0.1)
    length: float | tuple[float, float, float] = (2.0, 2.0, 1.0)
    airspeed: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigma", _triple(self.sigma, "Turbulence.sigma"))
        object.__setattr__(self, "length", _triple(self.length, "Turbulence.length", positive=True))
        if not (math.isfinite(self.airspeed) and self.airspeed > 0):
            raise ValueError(f"Turbulence.airspeed must be > 0 [m/s], got {self.airspeed!r}")


def dryden_psd(omega: np.ndarray, sigma: float, L: float, V: float, axis: int) -> np.ndarray:
    """One-sided Dryden spectrum [(m/s)^2 / (rad/s)] at ``omega`` [rad/s] (integrates to sigma^2 over
    [0, inf)): axis 0 the longitudinal form, axes 1-2 the lateral/vertical form."""
    w = np.asarray(omega, dtype=float)
    x = (L * w / V) ** 2
    if axis == 0:
        return sigma**2 * 2 * L / (math.pi * V) / (1 + x)
    return sigma**2 * L / (math.pi * V) * (1 + 3 * x) / (1 + x) ** 2


def _shaping(T: float, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of a unit-variance shaping filter with the Dryden form of ``axis`` (T = L / V)."""
    if axis == 0:  # 1 / (1 + T s)
        A, B, C = np.array([[-1.0 / T]]), np.array([[1.0 / T]]), np.array([[1.0]])
    else:  # (1 + sqrt(3) T s) / (1 + T s)^2, controllable canonical form
        A = np.array([[0.0, 1.0], [-1.0 / T**2, -2.0 / T]])
        B = np.array([[0.0], [1.0]])
        C = np.array([[1.0 / T**2, math.sqrt(3.0) / T]])
    P = solve_continuous_lyapunov(A, -B @ B.T)  # stationary covariance for unit white noise
    var = float((C @ P @ C.T)[0, 0])
    return A, B, C / math.sqrt(var)


@lru_cache(maxsize=64)
def _discrete_filter(T: float, axis: int, dt: float):
    """(Ad, Lq, C, Lp) of the unit-variance Dryden shaping filter of ``axis`` sampled every ``dt``:
    ``x+ = Ad x + Lq z`` (exact discretisation, Van Loan), output ``C x``, stationary covariance
    ``Lp Lp^T`` (cached: every reset of every vehicle uses the same few)."""
    A, B, C = _shaping(T, axis)
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -A, B @ B.T, A.T
    E = expm(M * dt)
    Ad = E[n:, n:].T
    Qd = Ad @ E[:n, n:]
    Lq = np.linalg.cholesky(0.5 * (Qd + Qd.T) + 1e-300 * np.eye(n))
    P = solve_continuous_lyapunov(A, -B @ B.T)
    Lp = np.linalg.cholesky(P + 1e-300 * np.eye(n))
    for a in (Ad, Lq, C, Lp):
        a.setflags(write=False)
    return Ad, Lq, C, Lp


@dataclass(frozen=True, kw_only=True)
class Gusts:
    """Discrete 1-cosine gusts: onsets as a Poisson process, each ``a (1 - cos(2 pi s / d)) / 2``
    for s in [0, d] along a random horizontal direction (and a third of it vertically).

    Attributes:
        rate: mean gusts per second [1/s]. amplitude: (lo, hi) peak speed [m/s].
        duration: (lo, hi) gust length d [s].
    """

    rate: float = 0.2
    amplitude: tuple[float, float] = (0.5, 2.0)
    duration: tuple[float, float] = (0.5, 2.0)

    def __post_init__(self) -> None:
        ok = math.isfinite(self.rate) and self.rate >= 0
        for pair, positive in ((self.amplitude, False), (self.duration, True)):
            lo, hi = (float(v) for v in pair)
            ok &= math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi and (lo > 0 or not positive)
        if not ok:
            raise ValueError(f"Gusts needs rate >= 0 and intervals 0 <= lo <= hi (durations > 0), got {self}")


@dataclass(frozen=True, kw_only=True)
class Wind:
    """World-frame air velocity: mean + turbulence + gusts (each optional).

    Attributes:
        mean: steady wind [m/s], world frame.
        turbulence: Dryden turbulence, or None. gusts: discrete gusts, or None.
    """

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: Turbulence | None = None
    gusts: Gusts | None = None

    def __post_init__(self) -> None:
        m = np.broadcast_to(np.asarray(self.mean, dtype=float), (3,))
        if not np.all(np.isfinite(m)):
            raise ValueError(f"Wind.mean must be finite, got {self.mean}")
        object.__setattr__(self, "mean", tuple(float(x) for x in m))

    @property
    def is_still(self) -> bool:
        return self.mean == (0.0, 0.0, 0.0) and self.turbulence is None and self.gusts is None


class WindProcess:
    """Draws a :class:`Wind` on a fixed time step, continuing from call to call (turbulence filter
    states and running gusts carry over), from a numpy ``Generator``."""

    def __init__(self, wind: Wind, dt: float, rng: np.random.Generator, mean=None) -> None:
        self.wind, self.dt = wind, float(dt)
        # own streams for turbulence and gusts, seeded from ``rng``: the samples do not depend on
        # how a flight's steps are split into calls
        s_turb, s_gust = rng.integers(2**63, size=2)
        self.rng, self._rng_gust = np.random.default_rng(int(s_turb)), np.random.default_rng(int(s_gust))
        self.mean = np.asarray(wind.mean if mean is None else mean, dtype=float)
        self.t = 0.0
        self._filters = []
        tb = wind.turbulence
        if tb is not None:
            for axis in range(3):
                if tb.sigma[axis] == 0:
                    self._filters.append(None)
                    continue
                Ad, Lq, C, Lp = _discrete_filter(tb.length[axis] / tb.airspeed, axis, self.dt)
                x0 = Lp @ self.rng.standard_normal(Ad.shape[0])  # stationary start
                self._filters.append([Ad, Lq, C * tb.sigma[axis], x0])
        self._gusts: list[tuple[float, float, np.ndarray]] = []  # (onset, duration, peak vector)
        self._next_gust = self._draw_onset(0.0)

    def _draw_onset(self, after: float) -> float:
        g = self.wind.gusts
        if g is None or g.rate == 0:
            return math.inf
        return after + float(self._rng_gust.exponential(1.0 / g.rate))

    def sample(self, K: int) -> np.ndarray:
        """(K, 3) world wind velocity [m/s] at the next K steps (the first at the current time)."""
        out = np.tile(self.mean, (K, 1))
        live_filters = [f for f in self._filters if f is not None]
        dims = [f[0].shape[0] for f in live_filters]
        Z = self.rng.standard_normal((K, sum(dims))) if dims else None  # one draw a step for all axes
        offsets = np.cumsum([0] + dims)
        i = -1
        for axis, f in enumerate(self._filters):
            if f is None:
                continue
            i += 1
            Ad, Lq, C, x = f
            z = Z[:, offsets[i]:offsets[i + 1]]
            ys = np.empty(K)
            if _compiled_filter is not None:  # the same recursion, compiled (~100x faster)
                x = np.array(x, dtype=float)
                _compiled_filter(Ad, Lq, np.ascontiguousarray(C[0]), x, np.ascontiguousarray(z), ys)
            else:  # pragma: no cover - where numba is missing
                for k in range(K):
                    ys[k] = float(C[0] @ x)
                    x = Ad @ x + Lq @ z[k]
            f[3] = x
            out[:, axis] += ys
        t = self.t + self.dt * np.arange(K)
        g = self.wind.gusts
        while g is not None and self._next_gust <= t[-1]:
            r = self._rng_gust
            az, a, d = r.uniform(-math.pi, math.pi), r.uniform(*g.amplitude), r.uniform(*g.duration)
            peak = a * np.array([math.cos(az), math.sin(az), r.uniform(-1, 1) / 3])
            self._gusts.append((self._next_gust, d, peak))
            self._next_gust = self._draw_onset(self._next_gust)
        live = []
        for onset, d, peak in self._gusts:
            s = t - onset
            on = (s >= 0) & (s <= d)
            out[on] += 0.5 * (1 - np.cos(2 * math.pi * s[on] / d))[:, None] * peak
            if onset + d > t[-1]:
                live.append((onset, d, peak))
        self._gusts = live
        self.t = float(t[-1] + self.dt)
        return out


_compiled_filter = kernel("linear_filter")


@dataclass(frozen=True, kw_only=True)
class Randomization:
    """Per-reset parameter draws: each factor uniform in ``1 +- range`` (a fraction).

    Attributes:
        mass, inertia (per axis), thrust (k_f), moment (k_m), motor_tau, drag (rotor and frame
        terms together): relative ranges [-]. wind: radius [m/s] of a horizontal mean wind drawn
        uniformly in direction and in [0, wind] in speed, added to the wind's mean.
    """

    mass: float = 0.1
    inertia: float = 0.1
    thrust: float = 0.1
    moment: float = 0.1
    motor_tau: float = 0.1
    drag: float = 0.2
    wind: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mass", "inertia", "thrust", "moment", "motor_tau", "drag"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"Randomization.{name} must be a fraction in [0, 1), got {v!r}")
        if not (math.isfinite(self.wind) and self.wind >= 0):
            raise ValueError(f"Randomization.wind must be >= 0 [m/s], got {self.wind!r}")

    def draw(self, rng: np.random.Generator) -> dict:
        """One draw: factors ``mass``, ``inertia`` (3,), ``thrust``, ``moment``, ``motor_tau``,
        ``drag`` and a horizontal ``wind`` (3,) [m/s]."""
        u = lambda r, n=None: 1.0 + rng.uniform(-r, r, n)  # noqa: E731
        az, speed = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, self.wind)
        return {"mass": float(u(self.mass)), "inertia": u(self.inertia, 3), "thrust": float(u(self.thrust)),
                "moment": float(u(self.moment)), "motor_tau": float(u(self.motor_tau)), "drag": float(u(self.drag)),
                "wind": speed * np.array([math.cos(az), math.sin(az), 0.0])}


NOMINAL_DRAW = {"mass": 1.0, "inertia": np.ones(3), "thrust": 1.0, "moment": 1.0, "motor_tau": 1.0, "drag": 1.0,
                "wind": np.zeros(3)}
