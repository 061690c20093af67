"""Piecewise trajectory synthesis over a waypoint course, with optional replanning (paper,
"Applications": Piecewise Trajectory Synthesis; Replanning under Non-Rest Boundary Conditions).

Segment k is planned from the *planned* state at the end of segment k-1 — its pose, twist and
twist derivative, so the concatenated trajectory is C^1 in twist — to waypoint k. With
``replan_fraction=f``, each segment is flown for ``f`` of its duration, then a new plan starts from
the planned state there towards an updated goal (the waypoint moved by ``goal_shift``), as a
vehicle would replan when its goal moves. Everything is planned in planning units
(:mod:`se3gym.envs.units`) and returned in SI.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from se3gym.envs.course import Course, check_legs, pass_through
from se3gym.envs.units import PlanningUnits
from se3gym.trajectory import Boundary, TwistPolynomial

#: A planner maps a batched problem from I to ``g`` (planning units) and a metric to plans.
#: ``planner(boundary (1,), W (1, 6, 6)) -> TwistPolynomial (1,)`` in planning units; a planner with the
#: attribute ``needs_start_attitude = True`` is called with ``R0=`` (1, 3, 3) as well.
Planner = Callable[..., TwistPolynomial]


def restrict(poly: TwistPolynomial, fraction: float) -> TwistPolynomial:
    """The first ``fraction`` of a trajectory as a trajectory of its own (duration ``fraction T``).

    In normalised time ``u = t / T``: ``u' = t / (f T)``, so ``a'_j = a_j f^j`` exactly.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    a = poly.normalized
    j = torch.arange(a.shape[-1], dtype=a.dtype, device=a.device)
    return TwistPolynomial.from_normalized(a * fraction**j, poly.T * fraction)


@dataclass
class Segment:
    """One planned piece: SI polynomial from world pose ``g0``; ``goal`` the pose it aimed at."""

    poly: TwistPolynomial
    g0: np.ndarray
    goal: np.ndarray
    waypoint: int
    replanned: bool
    plan_ms: float

    def end_pose(self, n_steps: int = 128) -> np.ndarray:
        return self.g0 @ self.poly.end_pose(n_steps).detach().cpu().numpy()


#: Longest poly4d piece [s] of a smoothed reference (:meth:`CoursePlan.reference`).
SMOOTH_PIECE = 0.25


@dataclass
class CoursePlan:
    """The segments of a course, in flight order; ``goals`` (K, 4, 4) are the final goals."""

    segments: list[Segment] = field(default_factory=list)
    goals: np.ndarray | None = None

    @property
    def total_time(self) -> float:
        return float(sum(float(s.poly.T) for s in self.segments))

    def plan_ms_per_segment(self) -> float:
        return float(np.mean([s.plan_ms for s in self.segments])) if self.segments else 0.0

    def reference(self, dt: float = 0.01, smooth: bool = False, max_piece: float = SMOOTH_PIECE):
        """The whole plan as one ``quad_sim.FlatReference`` (segments laid end to end).

        With ``smooth`` the reference is the Crazyflie's poly4d fit of it (``quad_sim.poly4d.fit``:
        7th-degree pieces of at most ``max_piece`` [s] per segment, continuous through snap where
        they meet, exact in position, velocity and acceleration at both ends), which is what the
        vehicle's high-level commander would fly from an upload (``se3gym export``). Segments meet
        with continuous twist and twist derivative, but each chooses its own jerk, so the body rate
        a quadrotor must fly steps where they meet; the fit spreads that step over the neighbouring
        pieces, within a fraction of a millimetre of the plan.
        """
        from quad_sim import FlatReference
        from quad_sim.flatness import reference_from_twist

        ref = FlatReference.concatenate([reference_from_twist(s.poly, s.g0, dt) for s in self.segments])
        if not smooth:
            return ref
        from quad_sim.poly4d import fit, piece_breaks

        t = ref.t - ref.t[0]
        yaw = np.unwrap(ref.yaw)
        pieces = fit(t, np.column_stack([ref.x, yaw]), piece_breaks([float(s.poly.T) for s in self.segments], max_piece),
                     velocity=np.column_stack([ref.x_dot, ref.yaw_dot]),
                     acceleration=np.column_stack([ref.x_ddot, ref.yaw_ddot]))
        return pieces.reference(dt).shifted(float(ref.t[0]))

    def planned_poses(self, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """The planned SE(3) motion on the grid of :meth:`reference` (segments laid end to end):
        ``(t (M,) [s] from 0, g (M, 4, 4) world poses)``."""
        import math

        ts, gs, t0 = [], [], 0.0
        for i, s in enumerate(self.segments):
            T = float(s.poly.T)
            n = max(1, math.ceil(T / dt - 1e-9))
            g = s.g0 @ s.poly.poses(n).detach().cpu().numpy().astype(float)
            t = t0 + np.linspace(0.0, T, n + 1)
            start = 1 if i else 0
            ts.append(t[start:])
            gs.append(g[start:])
            t0 += T
        return np.concatenate(ts), np.concatenate(gs)

    def terminal_errors(self) -> np.ndarray:
        """(K,) distance [m] between each waypoint's last segment end and its goal."""
        out = {}
        for s in self.segments:
            out[s.waypoint] = float(np.linalg.norm(s.end_pose()[:3, 3] - s.goal[:3, 3]))
        return np.array([out[k] for k in sorted(out)])


def _plan_one(planner: Planner, W: Tensor, units: PlanningUnits, g0: np.ndarray, goal: np.ndarray,
              xi0: np.ndarray, dxi0: np.ndarray, xiT: np.ndarray, dxiT: np.ndarray) -> tuple[TwistPolynomial, float]:
    rel = np.linalg.solve(g0, goal)
    f64 = lambda a: torch.as_tensor(np.asarray(a, dtype=float), dtype=torch.float64)  # noqa: E731
    I = torch.eye(4, dtype=torch.float64)
    bd = Boundary(I, units.pose_to_planning(f64(rel)), units.twist_to_planning(f64(xi0)),
                  units.twist_to_planning(f64(xiT)), units.twist_to_planning(f64(dxi0), order=1),
                  units.twist_to_planning(f64(dxiT), order=1))
    t0 = time.perf_counter()
    with torch.no_grad():
        if getattr(planner, "needs_start_attitude", False):  # e.g. finetune.aligned.AlignedPlanner
            poly = planner(bd[None], W[None], R0=f64(g0[:3, :3])[None])
        else:
            poly = planner(bd[None], W[None])
    ms = 1e3 * (time.perf_counter() - t0)
    poly = units.poly_from_planning(poly[0])
    if not bool(torch.isfinite(poly.normalized).all()):
        raise ValueError("the planner returned a non-finite trajectory")
    return poly, ms


def plan_course(course: Course, planner: Planner, W: Tensor, units: PlanningUnits = PlanningUnits(), *,
                replan_fraction: float | None = None, goal_shift: float = 0.05, seed: int = 0,
                pass_speed: float = 0.15, waypoint_attitude: str = "level") -> CoursePlan:
    """Plan a course segment by segment.

    Args:
        course: the waypoints.
        planner: e.g. ``lambda bd, W: gen.plan(bd, W, refine=True)``; a planner with the attribute
            ``needs_start_attitude = True`` is also given ``R0=`` (1, 3, 3), the segment's world start
            attitude (``finetune.aligned.AlignedPlanner``: the alignment is with gravity).
        W: (6, 6) metric in planning units (``units.metric(mass, inertia)``).
        units: the planning length unit.
        replan_fraction: if given, replan at this fraction of every segment (paper: 0.3).
        goal_shift: how far [m] each goal moves at a replanning (uniform direction, seeded).
        seed: seed of the goal shifts.
        pass_speed: speed [m/s] through intermediate waypoints without given twists.
        waypoint_attitude: ``"level"`` or ``"thrust"``: how intermediate waypoints are passed
            (``se3gym.envs.course.pass_through``; ``"thrust"`` tilts them with the turn's acceleration).

    Returns:
        CoursePlan in SI.
    """
    if replan_fraction is not None and not 0.0 < replan_fraction < 1.0:
        raise ValueError(f"replan_fraction must be in (0, 1), got {replan_fraction}")
    check_legs(course, units.length)
    rng = np.random.default_rng(seed)
    xiT_all, dxiT_all, R_wp = pass_through(course, pass_speed, waypoint_attitude)
    goals = course.poses()
    goals[:, :3, :3] = R_wp
    g, xi, dxi = course.start_pose(), np.zeros(6), np.zeros(6)
    out = CoursePlan(goals=goals.copy())
    for k in range(course.K):
        goal = goals[k]
        poly, ms = _plan_one(planner, W, units, g, goal, xi, dxi, xiT_all[k], dxiT_all[k])
        if replan_fraction is not None:
            head = restrict(poly, replan_fraction)
            out.segments.append(Segment(head, g, goal, k, False, ms))
            g, xi, dxi = _end_state(head, g)
            shift = rng.normal(size=3)
            goal = goal.copy()
            goal[:3, 3] += goal_shift * shift / np.linalg.norm(shift)
            goals[k] = goal
            poly, ms = _plan_one(planner, W, units, g, goal, xi, dxi, xiT_all[k], dxiT_all[k])
            out.segments.append(Segment(poly, g, goal, k, True, ms))
        else:
            out.segments.append(Segment(poly, g, goal, k, False, ms))
        g, xi, dxi = _end_state(poly, g)
    out.goals = goals
    return out


def _end_state(poly: TwistPolynomial, g0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planned world pose, twist and twist derivative at the end of ``poly`` started at ``g0``."""
    T = poly.T.reshape(1)
    g = g0 @ poly.end_pose(128).detach().cpu().numpy()
    xi = poly.twist(T, order=0)[..., 0, :].detach().cpu().numpy()
    dxi = poly.twist(T, order=1)[..., 0, :].detach().cpu().numpy()
    return g, xi.reshape(6), dxi.reshape(6)
