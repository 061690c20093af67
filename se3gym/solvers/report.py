"""What every solver returns: the solve report, measured against the problem's limits.

``SolveReport`` is the one record the reference optimizer, BVP-Opt and BVP-NN all fill in, each
figure measured by :func:`measure` on the plan the solver returns (not on its internal state).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from se3gym.problem import Limits  # noqa: F401  (the limits a report is measured against; defined there)


@dataclass(frozen=True, kw_only=True)
class SolveReport:
    """Outcome of one solve, measured on the returned plan.

    Attributes:
        success: the solver met its convergence criteria and the plan meets the pose tolerance.
        reason: why it stopped (the underlying solver's message, or what check failed).
        pose_error: terminal pose error ``||log(gT^-1 g_hat_T)||_W^2`` [W units].
        energy: ``J_s`` of the plan [W units * s^(1 - 2(s-1))].
        el_residual: RMS over collocation points of ``||E_s||_W`` [W^(1/2) units].
        dyn_violation: ``c_dyn`` of :meth:`Limits.violation` [-] (0 when no limit applies).
        iterations: iterations the solver used (its own count; see each solver's docs).
        time_s: wall-clock solve time [s].
        T: duration of the plan [s].
        method: which solver made the plan.
        loss_history: training loss per step (BVP-NN; empty for the other solvers).
    """

    success: bool
    reason: str
    pose_error: float
    energy: float
    el_residual: float
    dyn_violation: float
    iterations: int
    time_s: float
    T: float
    method: str
    loss_history: tuple[float, ...] = ()

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def measure(plan, boundary, W: Tensor, s: int, limits: "Limits | None", *, n_steps: int,
            n_points: int = 50) -> dict:
    """The figures of a :class:`SolveReport` for an unbatched plan, as floats.

    Args:
        plan: unbatched ``TwistPolynomial`` from the identity.
        boundary: unbatched ``Boundary``.
        W: (6, 6) metric.
        s: order.
        limits: dynamic limits (``None``: no limit, violation 0).
        n_steps: integration steps for the end pose (the solver's discretization).
        n_points: collocation points ``t_k = k T / n_points``, k = 1..n_points.

    Returns:
        dict with pose_error, energy, el_residual, dyn_violation, T.
    """
    from se3gym.trajectory import pose_error

    with torch.no_grad():
        tau = torch.arange(1, n_points + 1, dtype=plan.dtype) / n_points
        E = plan.el_residual(W, s, tau=tau)  # (M, 6)
        el = torch.sqrt(((E @ W) * E).sum(-1).mean())
        pe = pose_error(plan.end_pose(n_steps), boundary.relative(), W)
        viol = 0.0
        if limits is not None and s >= 2:
            viol = float(limits.violation([plan.twist(tau=tau, order=i) for i in range(min(s - 1, 2))]))
        return {"pose_error": float(pe), "energy": float(plan.energy(W, s)), "el_residual": float(el),
                "dyn_violation": viol, "T": float(plan.T)}
