"""One segment of a waypoint flight: the generator's proposal, residuals on it, the quadrotor
feasibility terms of the plan.

* :func:`resolve_generator` turns ``"pretrained" | "stage1" | "stage2"``, a checkpoint path or a
  ``Generator`` into a ``Generator``.
* :func:`propose` is :meth:`Generator.propose` for one segment: a
  :class:`~se3gym.generator.plan.Proposal` with the free coefficients ``c_f`` (1, 6, n_out) and the
  raw duration ``tau`` (1,); ``Proposal.plan(dc, dtau)`` adds residuals and completes, and with zero
  residuals it is exactly the plan ``Generator.plan(..., refine=...)`` returns.
* :func:`feasibility` measures the quadrotor terms of the fine-tuning on the SI plan: thrust-axis
  alignment, tilt, collective-thrust and rotor (moment) margins, peak body rate.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from se3gym.generator.plan import Proposal
from se3gym.trajectory import Boundary

__all__ = ["CHECKPOINTS", "Proposal", "feasibility", "propose", "resolve_generator"]

#: Shipped generator checkpoints by name, under ``assets/``.
CHECKPOINTS = {"pretrained": "generator.pt", "stage1": "generator_quad_stage1.pt", "stage2": "generator_quad_stage2.pt",
               "agile": "generator_quad_agile.pt", "sprint": "generator_quad_sprint.pt",
               "sprint_stage1": "generator_quad_sprint_stage1.pt"}


def resolve_generator(spec):
    """A ``Generator`` (returned as is), a name in :data:`CHECKPOINTS` or a checkpoint path -> a
    ``Generator`` in eval mode. ``FileNotFoundError`` names a missing file, ``ValueError`` a bad spec."""
    from se3gym.generator.model import Generator
    from se3gym.paths import ASSETS

    if isinstance(spec, Generator):
        return spec.eval()
    if spec is None:
        spec = "pretrained"
    if not isinstance(spec, (str, Path)):
        raise ValueError(f"generator must be a Generator, a checkpoint path or one of {sorted(CHECKPOINTS)}, "
                         f"got {type(spec).__name__}")
    path = ASSETS / CHECKPOINTS[spec] if str(spec) in CHECKPOINTS else Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"generator checkpoint not found: {path}"
                                + (f" (the {spec!r} model is not trained yet)" if str(spec) in CHECKPOINTS else ""))
    return Generator.load(path).eval()


@torch.no_grad()
def propose(gen, boundary: Boundary, W: Tensor, refine: bool = False) -> Proposal:
    """:meth:`Generator.propose` for a (1,)-batched boundary (planning units) and metric (1, 6, 6),
    without distribution warnings (the env reports its own feasibility terms); refinement as
    ``se3gym fly`` runs it (10 Gauss-Newton iterations at most)."""
    return gen.propose(boundary, W, refine=refine, max_iter=10, warn=False)


def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, -1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-300)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def feasibility(reference, R_plan: np.ndarray, params) -> dict[str, float]:
    """Quadrotor feasibility terms of a planned segment (paper, Model Adaptation for Quadrotors).

    Args:
        reference: the segment's ``quad_sim.FlatReference`` (SI, N samples).
        R_plan: (N, 3, 3) attitudes of the SE(3) plan at the same samples.
        params: ``quad_sim.QuadParams`` of the vehicle.

    Returns:
        ``thrust_axis_alignment`` max angle [rad] between the plan's body z axis and the direction
        of ``f_des = m (a + g e3)``; ``tilt`` max angle [rad] of f_des from world z; ``thrust_margin``
        min over t of the collective thrust's distance to [4 f_min, 4 f_max], over 4 f_max [-]
        (negative: infeasible); ``moment_margin`` min over t and rotors of the rotor thrust (from
        the inverse mixer of the flatness thrust and moments) to [f_min, f_max], over f_max [-];
        ``max_rate`` max body rate [rad/s] of the flatness attitude.
    """
    from quad_sim.flatness import flat_to_state

    with np.errstate(divide="ignore", invalid="ignore"):
        fs = flat_to_state(reference.x_ddot, reference.x_dddot, reference.x_ddddot, reference.yaw,
                           reference.yaw_dot, reference.yaw_ddot, params.mass, params.inertia)
    b3 = fs.force
    align = _angle_between(R_plan[:, :, 2], b3)
    tilt = _angle_between(b3, np.array([0.0, 0.0, 1.0]))
    f_lo, f_hi = params.thrust_min, params.thrust_max
    f = fs.thrust
    thrust_margin = np.minimum(4 * f_hi - f, f - 4 * f_lo) / (4 * f_hi)
    u = np.concatenate((f[:, None], fs.moment), -1) @ np.asarray(params.mixer_inv).T
    moment_margin = np.minimum(f_hi - u, u - f_lo).min(-1) / f_hi
    out = {
        "thrust_axis_alignment": float(np.max(align)),
        "tilt": float(np.max(tilt)),
        "thrust_margin": float(np.min(thrust_margin)),
        "moment_margin": float(np.min(moment_margin)),
        "max_rate": float(np.max(np.linalg.norm(fs.omega, axis=-1))),
    }
    for k, v in out.items():
        if not math.isfinite(v):
            raise ValueError(f"the plan is singular for the quadrotor ({k} is {v})")
    return out
