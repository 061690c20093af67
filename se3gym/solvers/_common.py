"""Argument checks and batching shared by the three solvers."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from se3gym.geometry import se3
from se3gym.geometry.metrics import check_metric
from se3gym.solvers import _poly
from se3gym.problem import Limits
from se3gym.trajectory import T_MAX, Boundary, MAX_DEGREE


def check_args(boundary: Boundary, W: Tensor, s: int, T, limits, degree, n_steps: int,
               require_T: bool = False) -> tuple[int, float, torch.Size]:
    """Validate the common solver arguments.

    Returns:
        ``(degree, T_max, batch)``: the degree (default filled in), the duration bound [s] and the
        broadcast batch shape of ``boundary`` and ``W``.
    """
    if not isinstance(boundary, Boundary):
        raise ValueError(f"boundary must be a se3gym.trajectory.Boundary, got {type(boundary).__name__}")
    if s not in (1, 2, 3) or isinstance(s, bool):
        raise ValueError(f"s must be 1, 2 or 3, got {s!r}")
    check_metric(W)
    if limits is not None and not isinstance(limits, Limits):
        raise ValueError(f"limits must be a Limits or None, got {type(limits).__name__}")
    T_max = limits.T_max if limits is not None else T_MAX
    if T is None and require_T:
        raise ValueError("this solver needs a fixed duration T [s]")
    if T is not None:
        T_val = torch.as_tensor(T, dtype=torch.float64)
        if not bool(torch.isfinite(T_val).all()) or not bool((T_val > 0).all()):
            raise ValueError(f"T must be finite and > 0 s, got {T}")
        if bool((T_val > T_max).any()):
            raise ValueError(f"T = {T} s exceeds T_max = {T_max} s")
    degree = _poly.default_degree(s) if degree is None else degree
    if not isinstance(degree, int) or isinstance(degree, bool) or not 2 * s - 2 <= degree <= MAX_DEGREE:
        raise ValueError(f"degree must be an int in {2 * s - 2}..{MAX_DEGREE} for s={s}, got {degree!r}")
    if not isinstance(n_steps, int) or isinstance(n_steps, bool) or n_steps < 1:
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    if limits is not None:
        limits.check_boundary(boundary, s)
    try:
        batch = torch.broadcast_shapes(boundary.shape, W.shape[:-2])
    except RuntimeError:
        raise ValueError(f"boundary batch {tuple(boundary.shape)} and W {tuple(W.shape)} do not broadcast") from None
    if T is not None and torch.as_tensor(T).dim() > 0:
        try:
            batch = torch.broadcast_shapes(batch, torch.as_tensor(T).shape)
        except RuntimeError:
            raise ValueError(f"T of shape {tuple(torch.as_tensor(T).shape)} does not broadcast to {tuple(batch)}") from None
    return degree, T_max, batch


def check_start(plan, batch: torch.Size, name: str) -> None:
    """A user-given starting plan must be an unbatched TwistPolynomial for an unbatched problem."""
    from se3gym.trajectory import TwistPolynomial

    if plan is None:
        return
    if not isinstance(plan, TwistPolynomial) or plan.shape:
        raise ValueError(f"{name} must be an unbatched TwistPolynomial")
    if batch:
        raise ValueError(f"{name} is for a single problem; loop over a batch")


def items(boundary: Boundary, W: Tensor, T, batch: torch.Size):
    """Yield ``(index, boundary, W, T)`` per problem: unbatched, float64 (SciPy's precision)."""
    b = boundary.expand(batch)
    if b.dtype != torch.float64:  # float32 poses are not orthonormal to float64 tolerance: re-project
        g0, gT = (se3.exp(se3.log(g.to(torch.float64), check=False)) for g in (b.g0, b.gT))
        b = Boundary(g0, gT, *(getattr(b, k).to(torch.float64) for k in ("xi0", "xiT", "dxi0", "dxiT")))
    Wb = W.expand(batch + (6, 6)).to(torch.float64)
    Tb = None if T is None else torch.as_tensor(T, dtype=torch.float64).expand(batch)
    for idx in np.ndindex(*batch):
        yield idx, b[idx] if batch else b, Wb[idx], None if Tb is None else float(Tb[idx])


def jacobian(y: Tensor, x: Tensor) -> Tensor:
    """(m, n) Jacobian of the (m,) output ``y`` w.r.t. the (n,) leaf ``x`` by reverse mode.

    One batched backward where the graph allows it, else one backward per output (custom
    autograd Functions in the graph may not support batched gradients).
    """
    eye = torch.eye(y.shape[0], dtype=y.dtype)
    try:
        (J,) = torch.autograd.grad(y, x, eye, retain_graph=True, is_grads_batched=True)
        return J
    except RuntimeError:
        return torch.stack([torch.autograd.grad(y[i], x, retain_graph=True)[0] for i in range(y.shape[0])])


def stack_plans(plans, batch: torch.Size, dtype: torch.dtype):
    """Unbatched float64 plans -> one TwistPolynomial of batch shape ``batch`` in ``dtype``."""
    from se3gym.trajectory import TwistPolynomial

    return TwistPolynomial.cat([p.reshape(1) for p in plans]).reshape(batch).to(dtype)
