"""Constraint satisfaction by construction: coefficient completion, duration map, pose error.

Completion (paper, "Constraint Satisfaction by Construction"; docs/design.md "Trajectory model"), in
normalised time ``tau = t / T`` with ``xi(t) = sum_j a_j tau^j``, so that
``xi^(k)(t) = T^-k sum_j j!/(j-k)! a_j tau^(j-k)``. Order ``s`` fixes ``xi^(k)`` for
``k <= s - 2`` at both ends, which determines the ``2 (s - 1)`` lowest coefficient vectors:

- start: ``a_k = T^k xi0^(k) / k!`` for k = 0..s-2;
- end: ``sum_j j!/(j-k)! a_j = T^k xiT^(k)`` for k = 0..s-2, solved for ``a_{s-1..2s-3}`` with a
  constant (s-1)x(s-1) integer matrix (s = 3: ``[[1, 1], [2, 3]]``); independent of T, so the
  result is exact to rounding for any duration and degree.

The free coefficients ``c_f = [a_{2s-2}, ..., a_n]`` are in normalised time (units of twist).
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from se3gym._checks import check_tensor
from se3gym.geometry import se3
from se3gym.geometry.metrics import check_metric
from se3gym.trajectory.boundary import Boundary
from se3gym.trajectory.polynomial import MAX_DEGREE, TwistPolynomial, _as_T, _check_s

T_EPS = 0.01   # s, smallest duration of `duration`
T_MAX = 10.0   # s, largest duration of `duration`


def n_free(degree: int, s: int) -> int:
    """Number of free coefficient vectors ``n + 1 - 2 (s - 1)`` of a degree-``n`` order-``s`` model."""
    return degree + 1 - 2 * (s - 1)


@lru_cache(maxsize=None)
def _end_inverse(s: int) -> np.ndarray:
    """Inverse of ``M[k, r] = (s-1+r)! / (s-1+r-k)!``, k, r = 0..s-2."""
    M = np.array([[math.perm(s - 1 + r, k) for r in range(s - 1)] for k in range(s - 1)], dtype=np.float64)
    return np.linalg.inv(M)


@lru_cache(maxsize=64)
def _tables(n: int, s: int, dtype: torch.dtype, device) -> tuple[Tensor, Tensor]:
    """Cached ``(ff, Minv)``: ff[k, j] = j!/(j-k)! (k = 0..s-2, j = 0..n) and :func:`_end_inverse`."""
    ff = torch.tensor([[float(math.perm(j, k)) for j in range(n + 1)] for k in range(s - 1)], dtype=dtype,
                      device=device)
    return ff, torch.as_tensor(_end_inverse(s), dtype=dtype, device=device)


def complete_coefficients(c_free: Tensor, boundary: Boundary, T: Tensor | float, s: int = 3) -> Tensor:
    """Normalised coefficients (..., 6, n+1) meeting the twist boundary data; see :func:`complete`."""
    _check_s(s)
    check_tensor(c_free, "c_free")
    if c_free.dim() < 2 or c_free.shape[-2] != 6:
        raise ValueError(f"c_free must have shape (..., 6, n_f), got {tuple(c_free.shape)}")
    if not isinstance(boundary, Boundary):
        raise ValueError(f"boundary must be a Boundary, got {type(boundary).__name__}")
    if boundary.dtype != c_free.dtype:
        raise ValueError(f"boundary dtype {boundary.dtype} differs from c_free dtype {c_free.dtype}")
    nf = c_free.shape[-1]
    n = nf - 1 + 2 * (s - 1)
    if nf < 1:
        raise ValueError(f"degree too low for s={s}: c_free needs at least 1 free coefficient "
                         f"(degree >= {2 * s - 2}), got shape {tuple(c_free.shape)}")
    if n > MAX_DEGREE:
        raise ValueError(f"degree {n} > {MAX_DEGREE}: for s={s} c_free may have at most "
                         f"{n_free(MAX_DEGREE, s)} columns, got {nf}")
    T = _as_T(T, c_free)
    try:
        batch = torch.broadcast_shapes(c_free.shape[:-2], boundary.shape, T.shape)
    except RuntimeError:
        raise ValueError(f"c_free {tuple(c_free.shape)}, boundary {tuple(boundary.shape)} and T "
                         f"{tuple(T.shape)} do not broadcast") from None
    c_free = c_free.expand(batch + c_free.shape[-2:])
    if s == 1:
        return c_free
    Tb = T.expand(batch)[..., None]  # (..., 1)
    nb = s - 1
    start = [Tb ** k * boundary.derivative(k, "start") / math.factorial(k) for k in range(nb)]
    ff, Minv = _tables(n, s, c_free.dtype, c_free.device)
    rhs = []
    for k in range(nb):
        known = sum(float(math.perm(i, k)) * start[i] for i in range(nb)) + c_free @ ff[k, 2 * nb:]
        rhs.append(Tb ** k * boundary.derivative(k, "end") - known)
    mid = torch.einsum("rk,k...c->r...c", Minv, torch.stack(rhs, 0))  # (nb, ..., 6)
    low = torch.stack(start + list(mid.unbind(0)), -1)  # (..., 6, 2 nb)
    return torch.cat((low, c_free), -1)


def complete(c_free: Tensor, boundary: Boundary, T: Tensor | float, s: int = 3) -> TwistPolynomial:
    """Coefficient completion: a twist polynomial meeting the boundary twist data by construction.

    Args:
        c_free: (..., 6, n_f) free coefficients ``a_{2s-2..n}`` in **normalised time**
            (``xi(t) = sum_j a_j (t/T)^j``, units of twist); degree ``n = n_f - 1 + 2 (s-1) <= 12``.
        boundary: :class:`Boundary`; uses ``xi^(k)`` at both ends for ``k <= s - 2``.
        T: duration [s] > 0, a number or (...) tensor (differentiable).
        s: order 1, 2 or 3.

    Returns:
        :class:`TwistPolynomial` with batch shape the broadcast of ``c_free``, ``boundary``, ``T``.
        The poses are not constrained here (the pose error is a loss, :func:`pose_error`).
    """
    a = complete_coefficients(c_free, boundary, T, s)
    return TwistPolynomial.from_normalized(a, T)


def duration(tau: Tensor, eps: float = T_EPS, T_max: float = T_MAX) -> Tensor:
    """Duration map ``T = min(softplus(tau) + eps, T_max)`` of a raw network output ``tau`` (...).

    Returns:
        (...) durations [s] in ``(eps, T_max]``.
    """
    check_tensor(tau, "tau")
    if not (eps > 0 and math.isfinite(eps)):
        raise ValueError(f"eps must be finite and > 0, got {eps}")
    if not (T_max > eps and math.isfinite(T_max)):
        raise ValueError(f"T_max must be finite and > eps={eps}, got {T_max}")
    return _duration(tau, eps, T_max)


def _duration(tau: Tensor, eps: float, T_max: float) -> Tensor:
    """:func:`duration` with its arguments trusted (the generator's inner calls)."""
    return torch.clamp(F.softplus(tau) + eps, max=T_max)


def pose_error(g_hat: Tensor, g_target: Tensor, W: Tensor) -> Tensor:
    """Terminal pose error ``|| log(g_target^-1 g_hat) ||_W^2``.

    Args:
        g_hat: (..., 4, 4) reached poses (e.g. :meth:`TwistPolynomial.end_pose`).
        g_target: (..., 4, 4) goal poses (relative goal ``g0^-1 gT`` for trajectories from I).
        W: (..., 6, 6) SPD metric.

    Returns:
        (...) squared W-norm of the body error twist (units of ``W`` times twist-integral^2).
    """
    check_tensor(g_hat, "g_hat", (4, 4))
    se3.check_pose(g_target, name="g_target")
    check_metric(W)
    e = se3.log(se3.inverse(g_target) @ g_hat, check=False)
    return (e * (W @ e.unsqueeze(-1)).squeeze(-1)).sum(-1)
