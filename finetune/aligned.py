"""Thrust-aligned planning: the exact-pose plan whose attitude is the one a quadrotor flies.

A quadrotor pushes along its body z axis, so along any flown path its attitude follows the thrust its
translation needs (differential flatness): ``b3 || a + g e3``. The generator plans an SE(3) motion, and
its attitude ``R(t)`` is only as aligned as the network learnt (stage 2). The flights refine every plan
onto the exact terminal pose, and that minimum-norm correction in the coefficients does not care about
the alignment: it undoes much of it (sprint courses at agility 4 through level waypoints: 12.2 deg
plan alignment, against 7.9 deg unrefined).

:class:`AlignedPlanner` replaces that correction. From the network's refined plan ``c_0`` it solves, per
problem, over the free coefficients ``c`` at the plan's duration

    min  |F_b,xy(c) / (m g)|^2 + w_p^2 |p(c) - p_0|^2 + w_h^2 |h(c) - h_0|^2 + w_f^2 |band(f(c))|^2
         + eps |c - c_0|^2                                                subject to  r(c) = 0

at the collocation times ``t_k = k T / points``: ``F_b,xy`` the desired force off the body z axis
(:func:`finetune.penalties.quad_state`, from the segment's world start attitude ``R0``), ``p`` the plan's
positions and ``h`` its heading (the world x, y of the body x axis) held near the refined plan's ``p_0``,
``h_0`` (the translation is what the vehicle flies: it stays, and the rotation turns to follow it; the
heading is free for the alignment and would otherwise wander), ``band`` the collective thrust's excess
beyond ``[thrust_min_weight m g, thrust_max]`` (a plan that aligns by dropping into a near free fall asks
for body rates that grow like ``1 / f``) and ``r(c) = log(gT^-1 g_hat_T(c))`` the terminal pose residual
(the boundary twists stay exact by the completion). A segment that ends at rest gets six more
equality rows, ``d^2 v / dt^2 = d^3 v / dt^3 = 0`` at ``T`` (``hover_ends``): there the translation's
jerk and snap are ``R`` times these, and a quadrotor at rest with zero body rate and angular
acceleration needs both zero (without them the plans stop with ~150 m/s^3 of jerk, and the flights
saturated their rotors in the last 40 ms of almost every sprint course). It takes ``iterations``
Gauss-Newton steps on the KKT system of the linearised problem (Jacobians by forward-mode autograd: 54
unknowns, ~270 residuals; the landing's Jacobian by reverse mode), then minimum-norm Gauss-Newton steps
on the equality rows alone until their norm is ``<= pose_tol`` (the landing). A problem whose result is
not finite, does not land, or is not better aligned than ``c_0`` gets ``c_0`` back (counted in
:attr:`AlignedPlanner.fallbacks`).

On the 50 held-out sprint courses at the sprint regime's setting (agility 4.2, waypoints tilted into
the turn, ideal physics, the shipped sprint model; ``assets/FINETUNE.md``) this takes the planned-vs-flown
attitude error from 11.9 to 3.2 deg at the same durations and speed (1.55 m/s), at 0.98 % rotor
saturation against 0.74 % and 1.6 mm tracking RMS against 3.8 (the pretrained model at that course
speed: 20 deg). It is the sprint regime's default (``se3gym fly``; ``--no-align`` for the refinement) and
``se3gym finetune eval --aligned`` measures it; it costs 0.3-0.4 s per segment on one CPU thread. The
damping ``eps`` is small on purpose: at ``1e-6`` it held the steps near ``c_0`` in directions the
residuals see only weakly, and the plans stayed 3.5 deg from the thrust (1.7 at ``1e-8`` with 8 steps).
"""
from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from finetune.penalties import QuadLimits, alignment_angle, quad_state
from se3gym._checks import check_tensor
from se3gym.geometry import se3
from se3gym.trajectory import Boundary, TwistPolynomial


@dataclass(frozen=True, kw_only=True)
class AlignConfig:
    """Weights and budgets of :class:`AlignedPlanner` (module docstring).

    Attributes:
        w_position: weight of the position anchor [1 / planning length unit].
        w_heading: weight of the heading anchor [-].
        w_thrust: weight of the thrust band [-]; thrust_min_weight: its floor [m g].
        points: collocation intervals.
        iterations: Gauss-Newton steps on the aligned problem; land_iterations: most landing steps.
        eps: coefficient damping (keeps the KKT matrix regular; larger values hold the plan back) [-].
        pose_tol: landing tolerance on ``|r|`` (plain norm, planning units; with the hover rows).
        hover_ends: a segment that ends at rest (zero twist and twist derivative) ends in a flat hover:
            the translation's jerk and snap vanish there (equality rows beside the pose).
    """

    w_position: float = 1.0
    w_heading: float = 1.0
    w_thrust: float = 10.0
    thrust_min_weight: float = 0.8
    points: int = 32
    iterations: int = 8
    land_iterations: int = 10
    eps: float = 1.0e-8
    pose_tol: float = 1.0e-9
    hover_ends: bool = True

    def __post_init__(self) -> None:
        for name in ("w_position", "w_heading", "w_thrust", "thrust_min_weight", "eps", "pose_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"AlignConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.eps <= 0 or self.pose_tol <= 0:
            raise ValueError(f"AlignConfig.eps and pose_tol must be > 0, got {self.eps!r}, {self.pose_tol!r}")
        for name, low in (("points", 1), ("iterations", 0), ("land_iterations", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise ValueError(f"AlignConfig.{name} must be an int >= {low}, got {v!r}")


class AlignedPlanner:
    """A planner for :func:`se3gym.envs.synthesis.plan_course` (module docstring): called with a
    planning-unit boundary (B,), metric (B, 6, 6) and the segments' world start attitudes ``R0``
    (B, 3, 3) or (3, 3), it returns the aligned plans, a (B,) planning-unit ``TwistPolynomial``.

    Args:
        gen: the generator (a float64 copy is used if it is not float64: the landing's tolerance is float64's).
        params: the vehicle (``quad_sim.QuadParams``): mass, inertia, thrust range.
        units: the planning units of the boundaries (``se3gym.envs.units.PlanningUnits``).
        config: :class:`AlignConfig`.

    Attributes:
        fallbacks: problems that got the refined plan back (not finite, not landed, not better aligned).
        planned: problems planned.
        last: per-problem figures of the last call: ``align_deg_before``, ``align_deg_after`` (mean
            angle between body z and the desired force at the collocation points), ``fallback``,
            ``pose_residual`` and ``hover_residual`` (the norms of the landed equality rows).
    """

    #: :func:`se3gym.envs.synthesis.plan_course` passes ``R0=`` to planners that set this.
    needs_start_attitude = True

    def __init__(self, gen, params, units, config: AlignConfig | None = None):
        if next(gen.parameters()).dtype != torch.float64:  # the landing's tolerance is float64's
            gen = copy.deepcopy(gen).double()
        if gen.cfg.variant != "hard":
            raise ValueError(f"AlignedPlanner needs a generator of the 'hard' variant (its completion keeps the boundary "
                             f"twists exact at any coefficients), got {gen.cfg.variant!r} (se3gym fly / export: "
                             f"--no-align plans with the exact-pose refinement)")
        self.gen, self.units = gen.eval(), units
        self.cfg = AlignConfig() if config is None else config
        self.limits = QuadLimits.from_params(params)
        self.fallbacks = 0
        self.planned = 0
        self.last: list[dict] = []

    def __call__(self, boundary: Boundary, W: Tensor, R0: Tensor | None = None) -> TwistPolynomial:
        if R0 is None:
            raise ValueError("AlignedPlanner needs the segments' world start attitudes R0 (B, 3, 3): the "
                             "alignment is with gravity")
        prop = self.gen.propose(boundary, W, refine=True, warn=False)
        B = prop.c.shape[0] if prop.c.dim() == 3 else None
        if B is None or B == 0 or tuple(prop.boundary.shape) != (B,):
            raise ValueError(f"AlignedPlanner plans a (B,) batch (B >= 1) of boundaries, got batch shape "
                             f"{tuple(boundary.shape)}")
        R0 = torch.as_tensor(R0, dtype=prop.c.dtype, device=prop.c.device)
        check_tensor(R0, "R0", (3, 3))
        if tuple(R0.shape[:-2]) not in ((), (B,)):
            raise ValueError(f"R0 must be (3, 3) or ({B}, 3, 3) for {B} boundaries, got {tuple(R0.shape)}")
        R0 = R0.expand(B, 3, 3)
        cs, self.last = [], []
        for b in range(B):
            c, rec = self._align_one(prop, b, R0[b])
            cs.append(c)
            self.last.append(rec)
            self.fallbacks += int(rec["fallback"])
        self.planned += B
        c = torch.stack(cs)
        a = self.gen.coefficients(c, prop.boundary, prop.T, prop.log_g)
        return TwistPolynomial._trusted(a, prop.T.expand(a.shape[:-2]))

    def _align_one(self, prop, b: int, R0: Tensor) -> tuple[Tensor, dict]:
        cfg, lim, units = self.cfg, self.limits, self.units
        bd, T, log_g = prop.boundary[b:b + 1], prop.T[b:b + 1], prop.log_g[b:b + 1]
        c0 = prop.c[b:b + 1].detach()
        shape = c0.shape
        g_inv = se3.inverse(se3.exp(se3.log(bd.gT, check=False)))  # the goal re-orthonormalised
        n_steps, P = self.gen.cfg.n_steps, cfg.points
        mg = lim.mass * lim.gravity

        def plan_of(x: Tensor) -> TwistPolynomial:
            a = self.gen.coefficients(x.reshape(shape), bd, T, log_g)
            return TwistPolynomial._trusted(a, T.expand(a.shape[:-2]))

        # a segment that ends at rest ends in a flat hover: with v, dv/dt and omega zero there, the
        # translation's jerk and snap are R d2v/dt2 and R d3v/dt3, so these vanish at T (6 more equality rows)
        hover = cfg.hover_ends and not bool(bd.xiT.any()) and not bool(bd.dxiT.any())
        n_eq = 12 if hover else 6
        j = torch.arange(self.gen.cfg.degree + 1, dtype=c0.dtype, device=c0.device)
        falling = torch.stack((j * (j - 1), j * (j - 1) * (j - 2)))  # d^k tau^j / dtau^k at tau = 1, k = 2, 3

        def parts(x: Tensor) -> tuple[Tensor, object, Tensor]:
            p = plan_of(x)
            r = se3.log(g_inv @ p.end_pose(n_steps), check=False).reshape(-1)
            if hover:  # in normalised time: T^k v^(k)(T), k = 2, 3
                r = torch.cat((r, (p.normalized[0, 3:, None, :] * falling).sum(-1).T.reshape(-1)))
            return r, quad_state(units.poly_from_planning(p), R0[None], lim, P), p.poses(P)[..., :3, 3].reshape(-1)

        def angle_deg(st) -> float:
            return float(torch.rad2deg(alignment_angle(st)).mean())

        x0 = c0.reshape(-1)
        with torch.no_grad():
            _, st0, pos0 = parts(x0)
        head0, before = st0.R[..., :2, 0].reshape(-1), angle_deg(st0)

        def residual(x: Tensor) -> Tensor:
            r, st, pos = parts(x)
            band = torch.relu(st.thrust / lim.thrust_max - 1.0) + torch.relu((cfg.thrust_min_weight * mg - st.thrust) / mg)
            return torch.cat((r, (st.F_body[..., :2] / mg).reshape(-1), cfg.w_position * (pos - pos0),
                              cfg.w_heading * (st.R[..., :2, 0].reshape(-1) - head0), cfg.w_thrust * band.reshape(-1)))

        x, nx = x0.clone(), x0.numel()
        eye = torch.eye(nx, dtype=x.dtype, device=x.device)
        f = residual(x)
        for _ in range(cfg.iterations):
            with torch.enable_grad(), warnings.catch_warnings():
                # (torch's forward-mode decompositions script themselves with the deprecated torch.jit)
                warnings.filterwarnings("ignore", message=r".*torch\.jit\.script.* is deprecated", category=FutureWarning)
                J = torch.autograd.functional.jacobian(residual, x, vectorize=True, strategy="forward-mode")
            Jp, Jo = J[:n_eq], J[n_eq:]
            K = torch.zeros(nx + n_eq, nx + n_eq, dtype=x.dtype, device=x.device)
            K[:nx, :nx] = Jo.T @ Jo + cfg.eps * eye
            K[:nx, nx:], K[nx:, :nx] = Jp.T, Jp
            rhs = torch.cat((-(Jo.T @ f[n_eq:] + cfg.eps * (x - x0)), -f[:n_eq]))
            try:
                step = torch.linalg.solve(K, rhs)[:nx]
            except torch.linalg.LinAlgError:  # a degenerate linearisation: keep what there is (or fall back)
                break
            if not bool(torch.isfinite(step).all()):
                break
            x = x + step
            f = residual(x)
        pose_of = lambda y: parts(y)[0]  # noqa: E731
        for _ in range(cfg.land_iterations):
            if not bool(torch.isfinite(f[:n_eq]).all()) or float(f[:n_eq].norm()) <= cfg.pose_tol:
                break
            with torch.enable_grad():
                Jp = torch.autograd.functional.jacobian(pose_of, x, vectorize=True)
            try:
                x = x - Jp.T @ torch.linalg.solve(Jp @ Jp.T, f[:n_eq])
            except torch.linalg.LinAlgError:
                break
            f = residual(x)
        with torch.no_grad():
            r, st1, _ = parts(x)
        after = angle_deg(st1)
        ok = bool(torch.isfinite(x).all()) and bool(torch.isfinite(r).all()) and float(r.norm()) <= cfg.pose_tol \
            and after < before
        rec = {"align_deg_before": before, "align_deg_after": after if ok else before, "fallback": not ok,
               "pose_residual": float(r[:6].norm()), "hover_residual": float(r[6:].norm()) if hover else 0.0}
        return (x.reshape(shape)[0] if ok else c0[0]).detach(), rec

