"""Levi-Civita connection and curvature of a left-invariant metric on SE(3), and its geodesics.

On left-invariant fields (constant body coordinates) with metric ``W`` (docs/design.md):

    nabla_x y = 1/2 ( ad(x) y - W^-1 ad(x)^T W y - W^-1 ad(y)^T W x )
    R(x, y) z = nabla_x nabla_y z - nabla_y nabla_x z - nabla_[x,y] z

Geodesics solve the Euler-Poincare equation ``W xi_dot = ad(xi)^T W xi`` with ``g_dot = g hat(xi)``.

For many evaluations with one metric build a :class:`LeviCivita` once: it validates ``W`` and
factors ``W^-1`` a single time, and its methods do no checks (the fast path).
"""
from __future__ import annotations

import torch
from torch import Tensor

from se3gym._checks import check_positive, check_tensor
from se3gym.geometry import se3
from se3gym.geometry.lie import bracket, coad
from se3gym.geometry.metrics import check_metric


def matvec(M: Tensor, x: Tensor) -> Tensor:
    """``M x`` for (..., n, n) ``M`` and (..., n) ``x`` with broadcasting; one GEMM for a single M."""
    if M.dim() == 2:
        return x @ M.transpose(-1, -2)
    return (M @ x.unsqueeze(-1)).squeeze(-1)


def metric_inverse(W: Tensor) -> Tensor:
    """``W^-1`` of SPD (..., 6, 6) ``W`` via its Cholesky factor (symmetrised)."""
    Winv = torch.cholesky_inverse(torch.linalg.cholesky(W))
    return 0.5 * (Winv + Winv.transpose(-1, -2))


class LeviCivita:
    """Levi-Civita connection of the left-invariant metric ``W``, with ``W^-1`` precomputed.

    Args:
        W: (..., 6, 6) SPD metric; its leading dims broadcast against those of the twists.
        Winv: optional precomputed ``W^-1`` (else factored here, once).
        check: validate ``W`` with :func:`se3gym.geometry.metrics.check_metric`.

    Methods take (..., 6) body twists and do no validation.
    """

    def __init__(self, W: Tensor, *, Winv: Tensor | None = None, check: bool = True) -> None:
        if check:
            check_metric(W)
        if Winv is not None:
            check_tensor(Winv, "Winv", (6, 6))
        self.W = W
        self.Winv = metric_inverse(W) if Winv is None else Winv

    def inner(self, x: Tensor, y: Tensor) -> Tensor:
        """``<x, y>_W``, (...) ."""
        return (x * matvec(self.W, y)).sum(-1)

    def sym(self, x: Tensor, y: Tensor) -> Tensor:
        """Symmetric part ``W^-1 (ad(x)^T W y + ad(y)^T W x)``."""
        return matvec(self.Winv, coad(x, matvec(self.W, y)) + coad(y, matvec(self.W, x)))

    def __call__(self, x: Tensor, y: Tensor) -> Tensor:
        """``nabla_x y`` for left-invariant ``x, y``, (..., 6)."""
        return 0.5 * (bracket(x, y) - self.sym(x, y))

    def curvature(self, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
        """``R(x, y) z`` for left-invariant fields, (..., 6)."""
        return self(x, self(y, z)) - self(y, self(x, z)) - self(bracket(x, y), z)

    def euler_poincare(self, xi: Tensor) -> Tensor:
        """Geodesic body acceleration ``xi_dot = W^-1 ad(xi)^T W xi`` (i.e. ``-nabla_xi xi``)."""
        return matvec(self.Winv, coad(xi, matvec(self.W, xi)))


def _same_dtype(W: Tensor, **tensors: Tensor) -> None:
    for nm, v in tensors.items():
        if v.dtype != W.dtype:
            raise ValueError(f"{nm} has dtype {v.dtype} but W has {W.dtype}; pass one dtype")


def _check_pair(x: Tensor, y: Tensor, W: Tensor, names: tuple[str, ...]) -> None:
    for v, nm in zip((x, y), names):
        check_tensor(v, nm, (6,))
    check_metric(W)
    _same_dtype(W, **dict(zip(names, (x, y))))


def levi_civita(x: Tensor, y: Tensor, W: Tensor, *, Winv: Tensor | None = None) -> Tensor:
    """Levi-Civita connection ``nabla_x y`` of left-invariant fields under metric ``W``.

    Args:
        x, y: (..., 6) body twists (omega [rad/s], v [m/s]).
        W: (..., 6, 6) SPD metric (broadcasts against the twists).
        Winv: optional precomputed ``W^-1`` (skips the factorisation).

    Returns:
        (..., 6) ``1/2 (ad(x) y - W^-1 ad(x)^T W y - W^-1 ad(y)^T W x)``.
    """
    _check_pair(x, y, W, ("x", "y"))
    return LeviCivita(W, Winv=Winv, check=False)(x, y)


def curvature(x: Tensor, y: Tensor, z: Tensor, W: Tensor, *, Winv: Tensor | None = None) -> Tensor:
    """Riemann curvature ``R(x, y) z = nabla_x nabla_y z - nabla_y nabla_x z - nabla_[x,y] z``.

    Args:
        x, y, z: (..., 6) left-invariant fields (body coordinates).
        W: (..., 6, 6) SPD metric.
        Winv: optional precomputed ``W^-1``.

    Returns:
        (..., 6).
    """
    _check_pair(x, y, W, ("x", "y"))
    check_tensor(z, "z", (6,))
    _same_dtype(W, z=z)
    return LeviCivita(W, Winv=Winv, check=False).curvature(x, y, z)


def _dexpinv(theta: Tensor, u: Tensor) -> Tensor:
    """``dexp_{-theta}^-1 u`` to the order RKMK4 needs: ``u + [theta, u]/2 + [theta, [theta, u]]/12``."""
    tu = bracket(theta, u)
    return u + 0.5 * tu + bracket(theta, tu) / 12.0


def _rkmk4_step(conn: LeviCivita, g: Tensor, xi: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """One Runge-Kutta-Munthe-Kaas step of order 4 for ``(g, xi)``; ``h`` is (..., 1)."""
    f = conn.euler_poincare
    k1 = f(xi)
    K1 = xi
    xi2 = xi + 0.5 * h * k1
    K2 = _dexpinv(0.5 * h * K1, xi2)
    k2 = f(xi2)
    xi3 = xi + 0.5 * h * k2
    K3 = _dexpinv(0.5 * h * K2, xi3)
    k3 = f(xi3)
    xi4 = xi + h * k3
    K4 = _dexpinv(h * K3, xi4)
    k4 = f(xi4)
    xi_new = xi + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    theta = h / 6.0 * (K1 + 2.0 * K2 + 2.0 * K3 + K4)
    return g @ se3._exp(theta), xi_new


def _prepare(W: Tensor, xi0: Tensor, T: Tensor | float, steps: int):
    check_metric(W)
    check_tensor(xi0, "xi0", (6,))
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}")
    T_t = T if isinstance(T, Tensor) else torch.as_tensor(T, dtype=xi0.dtype, device=xi0.device)
    check_tensor(T_t, "T")
    check_positive(T_t, "T")
    _same_dtype(W, xi0=xi0, T=T_t)
    shape = torch.broadcast_shapes(W.shape[:-2], xi0.shape[:-1], T_t.shape)
    xi = xi0.expand(shape + (6,))
    h = (T_t / steps).expand(shape)[..., None]
    g = torch.eye(4, dtype=xi0.dtype, device=xi0.device).expand(shape + (4, 4))
    return LeviCivita(W, check=False), g, xi, h


#: Default relative accuracy of :func:`geodesic`'s end pose and twist, per dtype, when no step
#: count is given (float32 cannot resolve much below its rounding).
GEODESIC_RTOL = {torch.float64: 1e-9, torch.float32: 1e-5}
_MIN_STEPS, _MAX_STEPS = 16, 1 << 16


def geodesic(W: Tensor, xi0: Tensor, T: Tensor | float, steps: int | None = None, *,
             rtol: float | None = None) -> tuple[Tensor, Tensor]:
    """Geodesic from the identity with initial body twist ``xi0``, integrated to time ``T``.

    Solves ``W xi_dot = ad(xi)^T W xi``, ``g_dot = g hat(xi)``, ``g(0) = I``, ``xi(0) = xi0`` with the
    4th-order Runge-Kutta-Munthe-Kaas method (RK4 on ``xi``, the same stages on the Lie algebra,
    ``g`` updated by the exponential: it stays in SE(3) to rounding). Global error ``O((T/steps)^4)``.

    Without ``steps`` the step count is chosen for accuracy: it doubles from 16 until the
    Richardson estimate of the end's error (the change from n/2 to n steps over 2^4 - 1) is below
    ``rtol`` relative to ``|xi0| T`` (pose, as ``|log(g^-1 g')|``) and ``|xi0|`` (twist) for every
    problem of the batch; the default ``rtol`` is :data:`GEODESIC_RTOL` of the dtype (1e-9 in
    float64). Where rounding stops the estimate from falling, or at 65536 steps, it returns the
    finest result with a ``RuntimeWarning`` naming the accuracy reached.

    Args:
        W: (..., 6, 6) SPD metric.
        xi0: (..., 6) initial body twist [rad/s, m/s].
        T: duration [s], > 0: a number or a (...) tensor.
        steps: number of equal steps (the fixed-step form); None: chosen by ``rtol``.
        rtol: relative accuracy of the adaptive form, > 0 (only without ``steps``).

    Returns:
        ``(g_T, xi_T)``: (..., 4, 4) pose at ``T`` and (..., 6) body twist at ``T``; leading dims
        are the broadcast of those of ``W``, ``xi0`` and ``T``.
    """
    if steps is not None:
        if rtol is not None:
            raise ValueError("give steps (fixed-step form) or rtol (adaptive form), not both")
        conn, g, xi, h = _prepare(W, xi0, T, steps)
        for _ in range(steps):
            g, xi = _rkmk4_step(conn, g, xi, h)
        return g, xi
    if rtol is None:
        rtol = GEODESIC_RTOL.get(xi0.dtype, 1e-9)
    if not (isinstance(rtol, (int, float)) and not isinstance(rtol, bool) and rtol > 0):
        raise ValueError(f"rtol must be a number > 0, got {rtol!r}")
    return _geodesic_adaptive(W, xi0, T, float(rtol))


def _geodesic_adaptive(W: Tensor, xi0: Tensor, T, rtol: float) -> tuple[Tensor, Tensor]:
    import warnings

    conn, g0, xi_0, h0 = _prepare(W, xi0, T, _MIN_STEPS)
    T_b = h0 * _MIN_STEPS  # (..., 1)
    scale_xi = xi_0.norm(dim=-1).clamp_min(torch.finfo(xi0.dtype).tiny)
    scale_g = (scale_xi * T_b[..., 0]).clamp_min(torch.finfo(xi0.dtype).tiny)

    def run(n: int) -> tuple[Tensor, Tensor]:
        g, xi, h = g0, xi_0, T_b / n
        for _ in range(n):
            g, xi = _rkmk4_step(conn, g, xi, h)
        return g, xi

    n = _MIN_STEPS
    g_a, xi_a = run(n)
    last = float("inf")
    while True:
        n *= 2
        g_b, xi_b = run(n)
        d_g = se3.log(se3.inverse(g_b) @ g_a, check=False).norm(dim=-1) / scale_g
        d_xi = (xi_b - xi_a).norm(dim=-1) / scale_xi
        est = float(torch.maximum(d_g, d_xi).max()) / 15.0 if d_g.numel() else 0.0
        if est <= rtol:
            return g_b, xi_b
        if n >= _MAX_STEPS or est > 0.5 * last:  # the cap, or rounding: halving the step no longer helps
            warnings.warn(f"geodesic: estimated relative error {est:.2g} at {n} steps, above rtol={rtol:g} "
                          f"({'the step cap' if n >= _MAX_STEPS else 'rounding of ' + str(xi0.dtype)})",
                          RuntimeWarning, stacklevel=3)
            return g_b, xi_b
        last, g_a, xi_a = est, g_b, xi_b


def geodesic_path(W: Tensor, xi0: Tensor, T: Tensor | float, steps: int = 64) -> tuple[Tensor, Tensor]:
    """Like :func:`geodesic` but returns the whole grid ``t_k = k T/steps``, ``k = 0..steps``.

    Returns:
        ``(g, xi)`` of shapes (..., steps + 1, 4, 4) and (..., steps + 1, 6).
    """
    conn, g, xi, h = _prepare(W, xi0, T, steps)
    gs, xis = [g], [xi]
    for _ in range(steps):
        g, xi = _rkmk4_step(conn, g, xi, h)
        gs.append(g)
        xis.append(xi)
    return torch.stack(gs, -3), torch.stack(xis, -2)
