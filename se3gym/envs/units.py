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
* angles and time are unchanged: a twist ``(omega, v)`` [rad/s, m/s] is ``(omega, v / ell)`` in
  planning units, and so is every time derivative of it; poses keep R and divide d by ell.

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

__all__ = ["QUAD_LENGTH_UNIT", "PlanningUnits"]

#: Length unit [m] of the quadrotor planning problems (the module docstring gives the choice).
QUAD_LENGTH_UNIT = 0.25


@dataclass(frozen=True, kw_only=True)
class PlanningUnits:
    """SI <-> planning-unit conversions (torch, any leading dims, dtype kept).

    Attributes:
        length: the planning length unit ell [m]; SI length = ell x planning length.
    """

    length: float = QUAD_LENGTH_UNIT

    def __post_init__(self) -> None:
        ok = isinstance(self.length, (int, float)) and not isinstance(self.length, bool)
        if not (ok and math.isfinite(self.length) and self.length > 0):
            raise ValueError(f"PlanningUnits.length must be a finite number > 0 [m], got {self.length!r}")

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

    def twist_to_planning(self, xi: Tensor) -> Tensor:
        """(..., 6) SI twist, or any time derivative of one [rad/s, m/s] -> planning (v / ell)."""
        out = xi.clone()
        out[..., 3:] = xi[..., 3:] / self.length
        return out

    def twist_from_planning(self, xi: Tensor) -> Tensor:
        """(..., 6) planning twist (or derivative) -> SI (v x ell)."""
        out = xi.clone()
        out[..., 3:] = xi[..., 3:] * self.length
        return out

    def _poly(self, poly: TwistPolynomial, factor: float) -> TwistPolynomial:
        a = poly.normalized
        s = torch.ones(6, 1, dtype=a.dtype, device=a.device)
        s[3:] = factor
        return TwistPolynomial.from_normalized(a * s, poly.T)

    def poly_to_planning(self, poly: TwistPolynomial) -> TwistPolynomial:
        """An SI twist polynomial in planning units (linear rows / ell, same duration)."""
        return self._poly(poly, 1.0 / self.length)

    def poly_from_planning(self, poly: TwistPolynomial) -> TwistPolynomial:
        """A planning-unit twist polynomial in SI (linear rows x ell, same duration); its poses from
        I are the planning poses with translations x ell."""
        return self._poly(poly, self.length)
