"""Poses from a twist polynomial: ``g_dot = g hat(xi)``, ``g(T) = g0 prod_k exp(Omega_k)``.

Two increments on the uniform grid ``t_k = k h``, ``h = T / n_steps``:

- ``"euler"``: the paper's piecewise-constant product, ``Omega_k = h xi(t_k)`` (order 1).
- ``"magnus4"``: two Gauss points ``t_k + h (1/2 -+ sqrt(3)/6)``,
  ``Omega_k = h/2 (xi_1 + xi_2) + sqrt(3) h^2 / 12 [xi_1, xi_2]`` (order 4). The bracket sign is
  the one for the right-multiplied (body) equation ``g_dot = g hat(xi)``; the textbook
  ``[xi_2, xi_1]`` belongs to ``Y' = A Y``. ``tests/trajectory`` measures the order.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from se3gym._checks import check_tensor
from se3gym.geometry import se3
from se3gym.geometry.lie import bracket

METHODS = ("magnus4", "euler")


def _check(n_steps: object, method: object) -> None:
    if not isinstance(n_steps, int) or isinstance(n_steps, bool) or n_steps < 1:
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")


def increments(poly, n_steps: int, method: str = "magnus4") -> Tensor:
    """Lie-algebra increments of a :class:`~se3gym.trajectory.TwistPolynomial`.

    Returns:
        (..., n_steps, 6) ``Omega_k`` (dimensionless rotation [rad] and displacement [m]).
    """
    _check(n_steps, method)
    k = torch.arange(n_steps, dtype=poly.dtype, device=poly.device)
    h = (poly.T / n_steps)[..., None, None]
    if method == "euler":
        return h * poly.twist(tau=k / n_steps)
    c = math.sqrt(3.0) / 6.0
    tau = torch.stack(((k + 0.5 - c) / n_steps, (k + 0.5 + c) / n_steps), -1).reshape(-1)
    xi = poly.twist(tau=tau).reshape(poly.shape + (n_steps, 2, 6))
    x1, x2 = xi[..., 0, :], xi[..., 1, :]
    return 0.5 * h * (x1 + x2) + (math.sqrt(3.0) / 12.0) * h * h * bracket(x1, x2)


def _start(poly, g0: Tensor | None) -> Tensor | None:
    if g0 is None:
        return None
    se3.check_pose(g0, name="g0")
    if g0.dtype != poly.dtype:
        raise ValueError(f"g0 must have dtype {poly.dtype}, got {g0.dtype}")
    try:
        torch.broadcast_shapes(g0.shape[:-2], poly.shape)
    except RuntimeError:
        raise ValueError(f"g0 of shape {tuple(g0.shape)} does not broadcast to the batch shape "
                         f"{tuple(poly.shape)}") from None
    return g0


def poses(poly, n_steps: int, method: str = "magnus4", g0: Tensor | None = None) -> Tensor:
    """Poses on the grid ``t_k = k T / n_steps``, k = 0..n_steps.

    Args:
        poly: TwistPolynomial with batch shape ``...``.
        n_steps: number of steps (>= 1).
        method: ``"magnus4"`` or ``"euler"``.
        g0: optional (..., 4, 4) start pose (default identity; by left invariance a problem from
            ``g0`` is the problem from I to ``g0^-1 gT``).

    Returns:
        (..., n_steps+1, 4, 4); the first entry is ``g0``.
    """
    g0 = _start(poly, g0)
    # steps first, (N, ..., 4, 4) contiguous, so each step's batch is one contiguous block
    steps = se3.exp(increments(poly, n_steps, method).movedim(-2, 0)).contiguous()
    batch = steps.shape[1:-2]
    start = (torch.eye(4, dtype=poly.dtype, device=poly.device) if g0 is None else g0).expand(batch + (4, 4))
    if torch.is_grad_enabled() and (steps.requires_grad or start.requires_grad):
        out = [start]
        for k in range(n_steps):
            out.append(out[-1] @ steps[k])
        return torch.stack(out, -3)
    out = torch.empty((n_steps + 1,) + batch + (4, 4), dtype=steps.dtype, device=steps.device)
    out[0] = start
    for k in range(n_steps):  # in place: no list of N + 1 tensors to stack
        torch.matmul(out[k], steps[k], out=out[k + 1])
    return out.movedim(0, -3)


def product(steps: Tensor) -> Tensor:
    """Ordered product ``steps[..., 0] @ steps[..., 1] @ ...`` of (..., N, 4, 4) as a pairwise tree."""
    check_tensor(steps, "steps", (4, 4), finite=False)
    x = steps.contiguous()
    while x.shape[-3] > 1:
        if x.shape[-3] % 2:
            head = x[..., :-1, :, :]
            y = head[..., 0::2, :, :] @ head[..., 1::2, :, :]
            x = torch.cat((y, x[..., -1:, :, :]), -3)
        else:
            x = x[..., 0::2, :, :] @ x[..., 1::2, :, :]
    return x[..., 0, :, :]


def end_pose(poly, n_steps: int, method: str = "magnus4", g0: Tensor | None = None) -> Tensor:
    """Pose at ``T``: ``g0 prod_k exp(Omega_k)``, (..., 4, 4)."""
    g0 = _start(poly, g0)
    g = product(se3.exp(increments(poly, n_steps, method)))
    return g if g0 is None else g0 @ g
