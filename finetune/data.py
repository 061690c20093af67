"""Stage-1 data: quadrotor-feasible boundary-value problems from sampled flat outputs (paper,
"Model Adaptation for Quadrotor Deployment").

Per problem, a flat trajectory is drawn: a position curve ``x(t)`` (one degree-9 polynomial per axis
in normalised time ``u = t / T``, Hermite-interpolating random position, velocity, acceleration,
jerk and snap at both ends) and a yaw curve ``psi(t)`` (a quintic through random heading, rate and
rate derivative). Ends are at rest (every derivative zero) by phase, as in the generator's data:
``RR`` both at rest, ``RM`` one end moving (which one drawn per problem), ``MM`` both moving.
``quad_sim.flatness.flat_to_state`` turns the end jets into the SE(3) boundary data:

* pose ``g = (R, x)`` with R from the desired force ``m (x_ddot + g e3)`` and the heading;
* body twist ``xi = (Omega, v)`` with ``v = R^T x_dot``;
* twist derivative ``xi_dot = (Omega_dot, v_dot)`` with ``v_dot = R^T x_ddot - Omega x v``
  (from ``x_ddot = d/dt (R v) = R (v_dot + Omega x v)``).

A curve is kept only if along it (``check_points`` samples) the collective thrust, body rate, tilt
and moments stay inside :class:`~finetune.penalties.QuadLimits` and its end data inside the
generator's ``Limits`` (planning units): the set is quadrotor-feasible by construction.
The problems are returned in planning units (:class:`se3gym.envs.units.PlanningUnits`) as a
:class:`QuadProblems`: the generator's ``ProblemSet`` (relative pose ``g0^-1 gT``, metric
``W_quad``) plus the world attitude ``R0`` of the start, which gravity needs (numpy float64 inside,
the requested torch dtype out).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from quad_sim.flatness import flat_to_state
from se3gym.envs.units import PlanningUnits
from se3gym.generator.data import FAMILIES, PHASES, ProblemSet, rate_score, split
from se3gym.problem import Limits

_POS_ORDERS = 5  # position, velocity, acceleration, jerk, snap at each end -> degree 9
_YAW_ORDERS = 3  # heading, rate, rate derivative at each end -> degree 5


@dataclass(frozen=True, kw_only=True)
class QuadDataConfig:
    """Ranges of the sampled flat outputs (SI) and the feasibility filter.

    Attributes:
        T_range: duration of the sampled flat curve [s] (uniform).
        displacement: radius of the ball of end displacements [m] (0.75 m is 3 planning units).
        v_max, a_max, jerk_max, snap_max: radii of the balls of the moving-end velocity [m/s],
            acceleration [m/s^2], jerk [m/s^3] and snap [m/s^4].
        yaw_change: largest heading change over the curve [rad].
        yaw_rate_max, yaw_acc_max: moving-end heading rate [rad/s] and its derivative [rad/s^2].
        boundary_fraction: end twist data must lie within this fraction of the generator's
            ``Limits`` (planning units) [-].
        check_points: samples along the curve checked against the quadrotor limits.
        phases: phases drawn, in equal shares.
        units: the planning units (length and time: ``PlanningUnits.agile(a)`` poses flights ``a``
            times faster than the gentle regime as the same planning problems).
        omega_max, tilt_max_deg: body-rate [rad/s] and tilt [deg] bounds of the feasibility filter
            (with the thrust and moment bounds of ``QuadLimits.from_params``); an explicit
            ``limits`` argument of :func:`sample_quad_problems` replaces them.
    """

    T_range: tuple[float, float] = (1.5, 4.0)
    displacement: float = 0.75
    v_max: float = 0.25
    a_max: float = 0.5
    jerk_max: float = 1.0
    snap_max: float = 2.0
    yaw_change: float = math.pi / 2
    yaw_rate_max: float = 0.5
    yaw_acc_max: float = 1.0
    boundary_fraction: float = 0.9
    check_points: int = 33
    phases: tuple[str, ...] = PHASES
    units: PlanningUnits = field(default_factory=PlanningUnits)
    omega_max: float = 3.0
    tilt_max_deg: float = 30.0

    def __post_init__(self) -> None:
        lo, hi = (float(x) for x in self.T_range)
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise ValueError(f"T_range must be 0 < lo <= hi [s], got {self.T_range}")
        object.__setattr__(self, "T_range", (lo, hi))
        for name in ("displacement", "v_max", "a_max", "jerk_max", "snap_max", "yaw_change",
                     "yaw_rate_max", "yaw_acc_max", "boundary_fraction", "omega_max", "tilt_max_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"QuadDataConfig.{name} must be a finite number > 0, got {v!r}")
        if not isinstance(self.check_points, int) or self.check_points < 2:
            raise ValueError(f"check_points must be an int >= 2, got {self.check_points!r}")
        ph = tuple(self.phases)
        if not ph or any(p not in PHASES for p in ph):
            raise ValueError(f"phases must be a non-empty subset of {PHASES}, got {self.phases!r}")
        object.__setattr__(self, "phases", ph)


@dataclass(frozen=True)
class QuadProblems:
    """Quadrotor problems in planning units: ``problems`` (from I to ``g0^-1 gT``, W = W_quad) and
    ``R0`` (N, 3, 3), the world attitude of each start (body to world)."""

    problems: ProblemSet
    R0: Tensor

    def __post_init__(self) -> None:
        if self.R0.shape != (len(self.problems), 3, 3):
            raise ValueError(f"R0 must be ({len(self.problems)}, 3, 3), got {tuple(self.R0.shape)}")

    def __len__(self) -> int:
        return len(self.problems)

    def __getitem__(self, idx) -> "QuadProblems":
        if isinstance(idx, int):
            idx = slice(idx, idx + 1) if idx != -1 else slice(-1, None)
        return QuadProblems(self.problems[idx], self.R0[idx])

    def boundary(self):
        return self.problems.boundary()

    @property
    def W(self) -> Tensor:
        return self.problems.W


def _hermite_matrix(orders: int) -> np.ndarray:
    """(2 K, 2 K) map from normalised-time coefficients to the u-derivatives 0..K-1 at u = 0, 1."""
    n = 2 * orders
    M = np.zeros((n, n))
    for k in range(orders):
        for j in range(k, n):
            f = math.factorial(j) / math.factorial(j - k)
            M[k, j] = f if j == k else 0.0
            M[orders + k, j] = f
    return M


def _poly_jets(b: np.ndarray, T: np.ndarray, u: np.ndarray, orders: int) -> list[np.ndarray]:
    """Time derivatives 0..orders-1 of ``sum_j b[..., j, :] u^j`` at ``u`` (P,), t = u T.

    Args:
        b: (N, n+1, D) normalised-time coefficients. T: (N,) [s]. u: (P,).

    Returns:
        list of (N, P, D) arrays, d^k/dt^k.
    """
    n = b.shape[1] - 1
    out = []
    for k in range(orders):
        j = np.arange(k, n + 1)
        f = np.array([math.factorial(i) / math.factorial(i - k) for i in j])
        V = f * u[:, None] ** (j - k)  # (P, n+1-k)
        out.append(np.einsum("pj,njd->npd", V, b[:, k:]) / T[:, None, None] ** k)
    return out


def _ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return radius * rng.uniform(size=(n, 1)) ** (1 / 3) * d


def _sample_curves(n: int, phase: str, cfg: QuadDataConfig, rng: np.random.Generator):
    """``n`` candidate flat curves: (T (N,), position coefficients (N, 10, 3), yaw (N, 6, 1),
    moving-start mask (N,), moving-end mask (N,))."""
    T = rng.uniform(*cfg.T_range, size=n)
    start_moves = np.full(n, phase == "MM")
    end_moves = np.full(n, phase == "MM")
    if phase == "RM":
        which = rng.uniform(size=n) < 0.5
        start_moves, end_moves = which, ~which
    radii = (cfg.v_max, cfg.a_max, cfg.jerk_max, cfg.snap_max)
    rhs = np.zeros((n, 2 * _POS_ORDERS, 3))
    rhs[:, _POS_ORDERS] = _ball(rng, n, cfg.displacement)
    yrhs = np.zeros((n, 2 * _YAW_ORDERS, 1))
    yrhs[:, 0, 0] = rng.uniform(-math.pi, math.pi, size=n)
    yrhs[:, _YAW_ORDERS, 0] = yrhs[:, 0, 0] + rng.uniform(-cfg.yaw_change, cfg.yaw_change, size=n)
    for end, moves in ((0, start_moves), (1, end_moves)):
        m = moves[:, None]
        for k, r in enumerate(radii, start=1):  # d^k x/du^k = T^k d^k x/dt^k
            rhs[:, end * _POS_ORDERS + k] = m * _ball(rng, n, r) * T[:, None] ** k
        for k, r in ((1, cfg.yaw_rate_max), (2, cfg.yaw_acc_max)):
            yrhs[:, end * _YAW_ORDERS + k, 0] = moves * rng.uniform(-r, r, size=n) * T**k
    b = np.linalg.solve(_hermite_matrix(_POS_ORDERS), rhs)
    c = np.linalg.solve(_hermite_matrix(_YAW_ORDERS), yrhs)
    return T, b, c, start_moves, end_moves


def _states(T, b, c, u, mass, inertia):
    """Flat-state along the curves at normalised times ``u``: (FlatState, x jets, yaw jets)."""
    x = _poly_jets(b, T, u, _POS_ORDERS)
    y = [a[..., 0] for a in _poly_jets(c, T, u, _YAW_ORDERS)]
    st = flat_to_state(x[2], x[3], x[4], y[0], y[1], y[2], mass, inertia)
    return st, x, y


def sample_quad_problems(n: int, params, cfg: QuadDataConfig | None = None, seed: int = 0,
                         dtype: torch.dtype = torch.float64, limits=None, gen_limits: Limits | None = None,
                         max_rounds: int = 200) -> QuadProblems:
    """``n`` quadrotor-feasible problems (module docstring), phases in equal shares, seeded.

    Args:
        n: problems. params: ``quad_sim.QuadParams`` (mass, inertia, thrust limits).
        cfg: sampling ranges. seed: numpy seed. dtype: float32 or float64 output.
        limits: :class:`~finetune.penalties.QuadLimits` of the feasibility filter (default from params).
        gen_limits: the generator's twist limits (planning units) the end data must respect.

    Returns:
        :class:`QuadProblems` in planning units.
    """
    from finetune.penalties import QuadLimits

    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    cfg = cfg or QuadDataConfig()
    lim = limits or QuadLimits.from_params(params, omega_max=cfg.omega_max, tilt_max_deg=cfg.tilt_max_deg)
    glim = gen_limits or Limits()
    rng = np.random.default_rng(seed)
    u = np.linspace(0.0, 1.0, cfg.check_points)
    counts = split(n, [1] * len(cfg.phases))
    parts = []
    for phase, k in zip(cfg.phases, counts):
        if k == 0:  # fewer problems than phases
            continue
        got, need = [], k
        for _ in range(max_rounds):
            if need <= 0:
                break
            m = 2 * need + 8
            T, b, c, moves0, movesT = _sample_curves(m, phase, cfg, rng)
            st, x, y = _states(T, b, c, u, params.mass, params.inertia)
            ok = lim.feasible_np(st)
            ends = _end_data(st, x, cfg.units)
            for key, moves in (("xi0", moves0), ("dxi0", moves0), ("xiT", movesT), ("dxiT", movesT)):
                ends[key] = ends[key] * moves[:, None]  # a rest end is exactly at rest (round-off ~1e-16)
            for order, (a0, a1) in enumerate(((ends["xi0"], ends["xiT"]), (ends["dxi0"], ends["dxiT"]))):
                b_w, b_v = glim.bounds(order)
                for a in (a0, a1):
                    ok &= np.linalg.norm(a[:, :3], axis=-1) <= cfg.boundary_fraction * b_w
                    ok &= np.linalg.norm(a[:, 3:], axis=-1) <= cfg.boundary_fraction * b_v
            idx = np.nonzero(ok)[0][:need]
            got.append({**{key: v[idx] for key, v in ends.items()}, "T": T[idx]})
            need -= idx.size
        if need > 0:
            raise ValueError(f"could not draw {k} feasible {phase} curves in {max_rounds} rounds: "
                             "the sampling ranges are too wide for the quadrotor limits")
        parts.append({key: np.concatenate([p[key] for p in got]) for key in got[0]} | {"phase": PHASES.index(phase)})
    return _to_problems(parts, params, cfg.units, glim, dtype)


def _end_data(st, x, units: PlanningUnits) -> dict[str, np.ndarray]:
    """Relative pose, end twists and twist derivatives (planning units: ``units``' length and time),
    start attitude."""
    ell = units.length
    R, omega, omega_dot = st.R, st.omega, st.omega_dot
    out = {}
    for name, i in (("0", 0), ("T", -1)):
        Ri = R[:, i]
        v = np.einsum("nji,nj->ni", Ri, x[1][:, i])  # R^T x_dot
        v_dot = np.einsum("nji,nj->ni", Ri, x[2][:, i]) - np.cross(omega[:, i], v)
        out["xi" + name] = units.twist_to_planning(np.concatenate((omega[:, i], v), -1))
        out["dxi" + name] = units.twist_to_planning(np.concatenate((omega_dot[:, i], v_dot), -1), order=1)
    g = np.zeros((R.shape[0], 4, 4))
    R0, RT = R[:, 0], R[:, -1]
    g[:, :3, :3] = np.swapaxes(R0, -1, -2) @ RT
    g[:, :3, 3] = np.einsum("nji,nj->ni", R0, x[0][:, -1] - x[0][:, 0]) / ell
    g[:, 3, 3] = 1.0
    out["g"], out["R0"] = g, R0
    return out


def _to_problems(parts: list[dict], params, units: PlanningUnits, glim: Limits, dtype) -> QuadProblems:
    cat = {k: np.concatenate([p[k] for p in parts]) for k in ("g", "xi0", "xiT", "dxi0", "dxiT", "R0", "T")}
    t = {k: torch.as_tensor(v, dtype=dtype) for k, v in cat.items()}
    N = t["g"].shape[0]
    phase = torch.cat([torch.full((len(p["T"]),), p["phase"], dtype=torch.int64) for p in parts])
    W = units.metric(params.mass, params.inertia, dtype=dtype).expand(N, 6, 6).clone()
    ev = torch.linalg.eigvalsh(W[:1])
    ps = ProblemSet(g=t["g"], xi0=t["xi0"], xiT=t["xiT"], dxi0=t["dxi0"], dxiT=t["dxiT"], W=W,
                    family=torch.full((N,), FAMILIES.index("WH"), dtype=torch.int64), phase=phase,
                    score_metric=(ev[:, -1] / ev[:, 0]).expand(N).clone(),
                    score_rate=rate_score(t["xi0"], t["xiT"], t["dxi0"], t["dxiT"], glim),
                    reversed=torch.zeros(N, dtype=torch.bool), perturbed=torch.zeros(N, dtype=torch.bool),
                    group=torch.arange(N), T_hint=units.time_to_planning(t["T"]))
    return QuadProblems(ps, t["R0"])
