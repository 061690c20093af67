"""Test-time refinement: damped Gauss-Newton (Levenberg-Marquardt) on the predicted coefficients.

The network's plan meets the twist boundary data exactly (coefficient completion) but the terminal
pose only approximately. Refinement drives the 6-vector residual

    r(c) = log(gT^-1 g_hat_T(c))      (g_hat_T: Magnus-4 with ``n_steps`` steps)

to zero over the predicted coefficients ``c`` (..., 6, n_c) (the head output). The normalised
coefficients are affine in it, ``a = a_0 + c M`` with a constant (n_c, n+1) map ``M`` (completion),
so the boundary derivatives stay exact at every iterate. Each iteration, per problem, takes the
minimum-norm damped step in the coefficient norm,

    delta = -J^T (J J^T + mu |r|_W^2 W^-1)^-1 r,

the minimiser of ``|r + J delta|_W^2 + mu |r|_W^2 |delta|^2``: it changes the network's trajectory
as little as possible. A step is kept only where it lowers ``|r|_W^2`` (else ``mu`` grows 10x for
that problem); problems stop once ``|r|_W^2 <= tol``. Float64 throughout.

Jacobian, ``jacobian="linearized"`` (default, cheap): the first variation of ``g_dot = g hat(xi)``
under ``xi -> xi + dxi`` moves the end pose to ``g_hat_T exp(eta)`` with
``eta = int_0^T Ad(g(T)^-1 g(t)) dxi(t) dt``, and ``log(X exp(eta)) = log X + J_r(r)^-1 eta + O(eta^2)``
with ``J_r(r) = J_l(-r)``. The integral runs by Simpson's rule over the integrator's grid poses, so
J is exact up to O(h^4): the iteration still converges (each step gains several digits) and costs
one pose sweep. ``jacobian="autograd"`` takes the exact Jacobian of the discrete map with
``torch.func.jacrev`` (slow; tests compare the two).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.func import jacrev

from se3gym.geometry import se3
from se3gym.geometry.lie import _skew
from se3gym.trajectory import TwistPolynomial


@dataclass
class RefineResult:
    """Outcome of :func:`gauss_newton`.

    Attributes:
        c: (B, 6, n_c) refined coefficients (float64).
        pose_error: (B,) final ``|r|_W^2``.
        iterations: (B,) int64 iterations each problem used.
        converged: (B,) bool, ``pose_error <= tol``.
        initial_error: (B,) ``|r|_W^2`` at ``c0``.
    """

    c: Tensor
    pose_error: Tensor
    iterations: Tensor
    converged: Tensor
    initial_error: Tensor


def _simpson(n: int, dtype: torch.dtype) -> Tensor:
    """(n+1,) Simpson weights on [0, 1] with n intervals (trapezoid if n is odd)."""
    w = torch.ones(n + 1, dtype=dtype)
    if n % 2 == 0:
        w[1:-1:2], w[2:-1:2] = 4.0, 2.0
        return w / (3.0 * n)
    w[0] = w[-1] = 0.5
    return w / n


def jacobian_grid(M: Tensor, n_steps: int) -> tuple[Tensor, Tensor]:
    """``(phi, wq)`` of :func:`pose_jacobian`: the (N+1, n_c) free basis functions on the
    integrator's grid and the (N+1,) Simpson weights (constant for a refinement run)."""
    u = torch.arange(n_steps + 1, dtype=M.dtype) / n_steps
    return (u[:, None] ** torch.arange(M.shape[1], dtype=M.dtype)) @ M.T, _simpson(n_steps, M.dtype)


def pose_jacobian(a: Tensor, T: Tensor, g_inv: Tensor, n_steps: int, M: Tensor,
                  with_jacobian: bool = True, grid: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor | None]:
    """Pose residual ``r = log(g_target^-1 g_hat_T)`` (b, 6) of normalised coefficients ``a``
    (b, 6, n+1) and, with ``with_jacobian``, its linearised Jacobian (b, 6, 6 n_c) in the head
    output ``c`` (``a = a0 + c M``; module docstring). ``g_inv``: (b, 4, 4) inverse goals;
    ``grid``: :func:`jacobian_grid` of ``M`` (computed here if None)."""
    poly = TwistPolynomial.from_normalized(a, T)
    if not with_jacobian:
        return se3.log(g_inv @ poly.end_pose(n_steps), check=False), None
    phi, wq = jacobian_grid(M, n_steps) if grid is None else grid
    G = poly.poses(n_steps)  # (b, N+1, 4, 4)
    r = se3.log(g_inv @ G[:, -1], check=False)
    # Ad(G_T^-1 G_q) = Ad(G_T^-1) Ad(G_q) and Ad(g) = [[R, 0], [hat(d) R, R]]: the quadrature
    # sum_q w_q phi_q Ad(G_q) needs only the weighted sums of R_q and hat(d_q) R_q (no 6x6 blocks)
    b = a.shape[0]
    R, d = G[..., :3, :3], G[..., :3, 3]
    D = torch.linalg.cross(d.unsqueeze(-2).expand_as(R), R.transpose(-1, -2), dim=-1).transpose(-1, -2)  # hat(d) R
    wphi = wq[:, None] * phi  # (N+1, n_c)
    SR = (R.reshape(b, -1, 9).transpose(1, 2) @ wphi).reshape(b, 3, 3, -1)  # (b, 3, 3, n_c)
    SD = (D.reshape(b, -1, 9).transpose(1, 2) @ wphi).reshape(b, 3, 3, -1)
    h = se3.inverse(G[:, -1])  # Ad(h) = [[Rh, 0], [hat(dh) Rh, Rh]]
    Rh, Dh = h[:, :3, :3], _skew(h[:, :3, 3]) @ h[:, :3, :3]
    top = torch.einsum("bij,bjkl->bikl", Rh, SR)
    low_left = torch.einsum("bij,bjkl->bikl", Dh, SR) + torch.einsum("bij,bjkl->bikl", Rh, SD)
    J_eta = torch.cat((torch.cat((top, torch.zeros_like(top)), 2), torch.cat((low_left, top), 2)), 1)
    J_eta = J_eta * T[:, None, None, None]  # (b, 6, 6, n_c)
    Jr_inv = torch.linalg.inv(se3.left_jacobian(-r))
    return r, torch.einsum("bij,bjkl->bikl", Jr_inv, J_eta).reshape(b, 6, -1)


def gauss_newton(a0: Tensor, M: Tensor, c0: Tensor, T: Tensor, g_target: Tensor, W: Tensor, n_steps: int, *,
                 tol: float = 1e-10, max_iter: int = 10, mu0: float = 1e-9,
                 jacobian: str = "linearized") -> RefineResult:
    """Batched Levenberg-Marquardt on the terminal pose (module docstring).

    Args:
        a0: (B, 6, n+1) normalised coefficients at ``c = 0`` (float64).
        M: (n_c, n+1) linear map: ``a = a0 + c @ M``.
        c0: (B, 6, n_c) start (the network's prediction).
        T: (B,) durations [s].
        g_target: (B, 4, 4) goal poses (relative to the start).
        W: (B, 6, 6) metrics (the residual's norm).
        n_steps: Magnus-4 steps of the end pose.
        tol: stop a problem once ``|r|_W^2 <= tol``.
        max_iter: iteration limit.
        mu0: initial relative damping.
        jacobian: ``"linearized"`` or ``"autograd"``.

    Returns:
        :class:`RefineResult`.
    """
    if jacobian not in ("linearized", "autograd"):
        raise ValueError(f"jacobian must be 'linearized' or 'autograd', got {jacobian!r}")
    g_inv = se3.inverse(g_target)
    Winv = torch.linalg.inv(W)
    grid = jacobian_grid(M, n_steps)

    def plan(c: Tensor, idx: Tensor) -> TwistPolynomial:
        return TwistPolynomial.from_normalized(a0[idx] + c @ M, T[idx])

    def residual(c: Tensor, idx: Tensor) -> Tensor:
        return se3.log(g_inv[idx] @ plan(c, idx).end_pose(n_steps), check=False)

    def err(r: Tensor, idx: Tensor) -> Tensor:
        return (r * (W[idx] @ r.unsqueeze(-1)).squeeze(-1)).sum(-1)

    def jac_linearized(c: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
        return pose_jacobian(a0[idx] + c @ M, T[idx], g_inv[idx], n_steps, M, grid=grid)

    def jac_autograd(c: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
        with torch.enable_grad():
            J = jacrev(lambda x: residual(x, idx).sum(0))(c)  # (6, b, 6, n_c)
        return residual(c, idx), J.permute(1, 0, 2, 3).reshape(len(idx), 6, -1)

    jac = jac_linearized if jacobian == "linearized" else jac_autograd
    B = c0.shape[0]
    every = torch.arange(B)
    c = c0.clone()
    e = err(residual(c, every), every)
    e0 = e.clone()
    iters = torch.zeros(B, dtype=torch.int64)
    mu = torch.full((B,), mu0, dtype=c.dtype)
    for _ in range(max_iter):
        active = e > tol
        if not bool(active.any()):
            break
        idx = active.nonzero().squeeze(-1)
        ca, ea = c[idx], e[idx]
        r, J = jac(ca, idx)
        A = J @ J.transpose(-1, -2) + (mu[idx] * ea)[:, None, None] * Winv[idx]
        step = -(J.transpose(-1, -2) @ torch.linalg.solve(A, r.unsqueeze(-1))).squeeze(-1)
        cand = ca + step.reshape(ca.shape)
        e_new = err(residual(cand, idx), idx)
        ok = torch.isfinite(e_new) & (e_new < ea)
        c[idx] = torch.where(ok[:, None, None], cand, ca)
        e[idx] = torch.where(ok, e_new, ea)
        mu[idx] = torch.where(ok, mu[idx] * 0.1, mu[idx] * 10.0).clamp(1e-15, 1e6)
        iters[idx] += 1
    return RefineResult(c=c, pose_error=e, iterations=iters, converged=e <= tol, initial_error=e0)
