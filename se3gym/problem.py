"""The problem definitions every part shares: dynamic limits and the boundary-data slack.

``Limits`` holds the dynamic-feasibility bounds of the paper's Problem (Loss Functions):
``||xi^(i)(t)|| <= lambda_d,i * xi^(i)_max`` for ``i = 0 .. s-2``, with the angular and the linear
part of each twist derivative bounded separately, plus the longest allowed duration ``T_max``.
The generator, its losses and data, the solvers and the fine-tuning import them from here.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from se3gym.geometry import so3

__all__ = ["BOUNDARY_SLACK", "Limits", "QUINTIC_PEAK_ACCEL", "QUINTIC_PEAK_SPEED"]

# Boundary data may exceed a limit by this relative amount (rounding in files, float32 data).
BOUNDARY_SLACK = 1e-6
# A rest-to-rest quintic covering a distance L in time T peaks at speed 15/8 L/T and at
# acceleration 10/sqrt(3) L/T^2; duration_hint inverts these.
QUINTIC_PEAK_SPEED = 15.0 / 8.0
QUINTIC_PEAK_ACCEL = 10.0 / math.sqrt(3.0)


@dataclass(frozen=True, kw_only=True)
class Limits:
    """Dynamic limits on the twist and its derivative, and the duration bound.

    Attributes:
        omega_max: angular speed bound ``|omega|`` [rad/s].
        v_max: linear (body) speed bound ``|v|`` [m/s].
        domega_max: angular acceleration bound ``|omega_dot|`` [rad/s^2].
        dv_max: linear acceleration bound ``|v_dot|`` [m/s^2].
        lambda_d: scaling ``(lambda_d,0, lambda_d,1)`` of the order-0 and order-1 bounds [-].
        T_max: longest allowed duration [s].
    """

    omega_max: float = 3.0
    v_max: float = 2.0
    domega_max: float = 6.0
    dv_max: float = 4.0
    lambda_d: tuple[float, float] = (1.0, 1.0)
    T_max: float = 10.0

    def __post_init__(self) -> None:
        for name in ("omega_max", "v_max", "domega_max", "dv_max", "T_max"):
            val = getattr(self, name)
            if not isinstance(val, (int, float)) or not math.isfinite(val) or val <= 0:
                raise ValueError(f"Limits.{name} must be a finite number > 0, got {val!r}")
        lam = tuple(self.lambda_d)
        if len(lam) != 2 or not all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in lam):
            raise ValueError(f"Limits.lambda_d must be two finite numbers > 0, got {self.lambda_d!r}")
        object.__setattr__(self, "lambda_d", (float(lam[0]), float(lam[1])))

    def bounds(self, order: int) -> tuple[float, float]:
        """(angular, linear) bound on ``xi^(order)`` after scaling by ``lambda_d``; order 0 or 1."""
        if order == 0:
            return self.lambda_d[0] * self.omega_max, self.lambda_d[0] * self.v_max
        if order == 1:
            return self.lambda_d[1] * self.domega_max, self.lambda_d[1] * self.dv_max
        raise ValueError(f"Limits bound twist derivatives of order 0 and 1, got order {order}")

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def normalized_rates(self, xi: Tensor, order: int) -> Tensor:
        """(..., 6) twist derivative of ``order`` -> (..., 2) ``(|omega|/bound, |v|/bound)`` [-]."""
        b_w, b_v = self.bounds(order)
        return torch.stack((xi[..., :3].norm(dim=-1) / b_w, xi[..., 3:].norm(dim=-1) / b_v), -1)

    def check_boundary(self, boundary, s: int) -> None:
        """Raise ``ValueError`` if boundary twist data of order ``<= s - 2`` exceed the bounds."""
        data = ((boundary.xi0, boundary.xiT), (boundary.dxi0, boundary.dxiT))
        for order in range(min(s - 1, 2)):
            for end, x in zip(("start", "end"), data[order]):
                r = self.normalized_rates(x, order)
                if bool((r > 1.0 + BOUNDARY_SLACK).any()):
                    what = ("twist", "twist derivative")[order]
                    raise ValueError(
                        f"boundary {what} at the {end} exceeds the limits: |omega|, |v| are "
                        f"{r.max(dim=0).values.tolist() if r.dim() > 1 else r.tolist()} times the bounds "
                        f"{self.bounds(order)}"
                    )

    def violation(self, derivs: list[Tensor]) -> Tensor:
        """Dynamic violation ``c_dyn`` of the paper (p = 2), in normalized units.

        ``c_dyn = mean_k sum_i sum_{angular, linear} relu(|xi^(i)(t_k)| / bound_i - 1)^2``.

        Args:
            derivs: ``[xi^(0), xi^(1), ...]`` at collocation points, each (..., M, 6); the list
                holds the orders ``0 .. s-2`` (empty for s = 1).

        Returns:
            (...) violation [-]; zero when every bound holds.
        """
        total = None
        for order, x in enumerate(derivs):
            excess = torch.relu(self.normalized_rates(x, order) - 1.0)
            term = (excess * excess).sum(-1).mean(-1)
            total = term if total is None else total + term
        if total is None:
            raise ValueError("violation needs at least one twist derivative")
        return total

    def duration_hint(self, g: Tensor, angle: Tensor | None = None) -> Tensor:
        """Heuristic duration of a rest-to-rest move by the relative pose ``g`` [s].

        The shortest T for which the rest-to-rest quintic over the rotation angle and over the
        distance stays within the speed and acceleration bounds, clamped to ``[0.1 s, T_max]``.

        Args:
            g: (..., 4, 4) relative pose ``g0^-1 gT``.
            angle: (...) its rotation angle [rad] if already known (``|log R|``), else computed.

        Returns:
            (...) duration [s].
        """
        if angle is None:
            angle = so3.log(g[..., :3, :3], check=False).norm(dim=-1)
        dist = g[..., :3, 3].norm(dim=-1)
        w0, v0 = self.bounds(0)
        w1, v1 = self.bounds(1)
        T = torch.stack(
            (
                QUINTIC_PEAK_SPEED * angle / w0,
                QUINTIC_PEAK_SPEED * dist / v0,
                torch.sqrt(QUINTIC_PEAK_ACCEL * angle / w1),
                torch.sqrt(QUINTIC_PEAK_ACCEL * dist / v1),
            ),
            -1,
        ).amax(-1)
        return T.clamp(min=0.1, max=self.T_max)
