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
with ``J_r(r) = J_l(-r)``. The integral runs by Simpson's rule over every k-th of the integrator's
grid poses (:func:`jacobian_stride`: 16 intervals for 64 steps), so J is exact up to O((k h)^4),
~3e-4 relative: the iteration still converges (each step gains several digits; the solution is
the exact discrete map's, whose residual decides) and costs one pose sweep per candidate (whose
grid poses give the next Jacobian). ``jacobian="autograd"`` takes the exact Jacobian of the discrete map with
``torch.func.jacrev`` (slow; tests compare the two).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.func import jacrev

from se3gym.geometry import se3
from se3gym.geometry.connection import metric_inverse
from se3gym.trajectory import _kernels, integrate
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


def jacobian_stride(n_steps: int) -> int:
    """Grid poses the refinement's Jacobian uses: every k-th of the ``n_steps`` steps, k the largest
    divisor leaving an even number >= 16 of intervals (1 if none does). Simpson on 16 intervals is
    accurate to ~3e-4 relative on the benchmark problems (64 steps: 4x fewer poses to keep and sum);
    that error only slows the convergence a little, it does not move the solution."""
    for k in range(n_steps // 16, 1, -1):
        if n_steps % k == 0 and (n_steps // k) % 2 == 0:
            return k
    return 1


def _cross0(a: Tensor, b: Tensor) -> Tensor:
    """Cross product of (3, ...) planes."""
    return torch.stack((a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]))


def _end_residual(R: Tensor, d: Tensor, g_inv: Tensor) -> Tensor:
    """``log(g_inv g_hat_T)`` (b, 6) from grid pose planes R (3, 3, Q, b), d (3, Q, b)."""
    return se3.log(g_inv @ se3.assemble_planes(R[:, :, -1], d[:, -1]), check=False)


def _jacobian_planes(R: Tensor, d: Tensor, r: Tensor, T: Tensor, grid: tuple[Tensor, Tensor]) -> Tensor:
    """Linearised Jacobian (b, 6, 6 n_c) of the pose residual ``r`` (b, 6) from the grid pose planes
    R (3, 3, Q, b), d (3, Q, b) of the current iterate (:func:`pose_jacobian`); ``grid`` is
    :func:`jacobian_grid` on those Q - 1 intervals."""
    phi, wq = grid
    b, n_c = r.shape[0], phi.shape[1]
    # Ad(G_T^-1 G_q) = Ad(G_T^-1) Ad(G_q) and Ad(g) = [[R, 0], [hat(d) R, R]]: the quadrature
    # sum_q w_q phi_q Ad(G_q) needs only the weighted sums of R_q and hat(d_q) R_q (no 6x6 blocks)
    D = torch.stack([_cross0(d, R[:, j]) for j in range(3)], 1)  # hat(d) R, (3, 3, Q, b)
    S = torch.matmul((wq[:, None] * phi).T, torch.cat((R, D)).reshape(18, -1, b))  # (18, n_c, b)
    S = S.permute(2, 0, 1).reshape(b, 6, 3 * n_c).contiguous()  # [[SR], [SD]]: rows (part, i), columns (j, l)
    # the end: A = J_r(r)^-1 Ad(G_T^-1) T, one (6, 6) matrix per problem; J = A [[SR, 0], [SD, SR]]
    Rh = R[:, :, -1].permute(2, 1, 0).contiguous()  # Ad(G_T^-1) = [[Rh, 0], [hat(dh) Rh, Rh]], dh = -Rh dT
    Dh = _skew(-(Rh @ d[:, -1].T.unsqueeze(-1)).squeeze(-1)) @ Rh
    Ad_inv = torch.cat((torch.cat((Rh, torch.zeros_like(Rh)), 2), torch.cat((Dh, Rh), 2)), 1)
    A = torch.linalg.solve(se3.left_jacobian(-r), Ad_inv * T[:, None, None]).contiguous()  # LAPACK: column-major
    # columns of the angular coefficients (A [[SR], [SD]]), then of the linear ones (A[:, 3:] SR)
    return torch.cat((torch.bmm(A, S), torch.bmm(A[:, :, 3:].contiguous(), S[:, :3])), 2)


def pose_jacobian(a: Tensor, T: Tensor, g_inv: Tensor, n_steps: int, M: Tensor,
                  with_jacobian: bool = True, grid: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor | None]:
    """Pose residual ``r = log(g_target^-1 g_hat_T)`` (b, 6) of normalised coefficients ``a``
    (b, 6, n+1) and, with ``with_jacobian``, its linearised Jacobian (b, 6, 6 n_c) in the head
    output ``c`` (``a = a0 + c M``; module docstring). ``g_inv``: (b, 4, 4) inverse goals;
    ``grid``: :func:`jacobian_grid` of ``M`` (computed here if None)."""
    poly = TwistPolynomial.from_normalized(a, T)
    if not with_jacobian:
        return se3.log(g_inv @ poly.end_pose(n_steps), check=False), None
    R, d = integrate.pose_planes(poly, n_steps)
    r = _end_residual(R, d, g_inv)
    return r, _jacobian_planes(R, d, r, T, jacobian_grid(M, n_steps) if grid is None else grid)


def _compiled(a0: Tensor, M: Tensor, c0: Tensor, T: Tensor, g_target: Tensor, W: Tensor, n_steps: int,
              tol: float, max_iter: int, mu0: float) -> RefineResult:
    """:func:`gauss_newton` by the compiled per-problem loop (:mod:`._refine_kernel`)."""
    from se3gym.generator._refine_kernel import gauss_newton_kernel

    f64 = torch.float64
    every = jacobian_stride(n_steps)
    phi, wq = jacobian_grid(M.to(f64), n_steps // every)
    arr = [x.detach().to(f64).contiguous().numpy() for x in (a0, M, c0, T, g_target, W)]
    arr[2] = arr[2].copy()  # c: refined in place
    VT = integrate._node_powers_T(a0.shape[-1], n_steps)
    wphi = (wq[:, None] * phi).contiguous().numpy()
    arr[1] = arr[1] @ VT  # M -> M VT (n_c, 2 N): the free coefficients' twists at the nodes, once
    B = c0.shape[0]
    err, err0 = np.empty(B), np.empty(B)
    iters = np.zeros(B, dtype=np.int64)
    _kernels.run(gauss_newton_kernel, B, *arr, VT, every, wphi, float(tol), int(max_iter), float(mu0),
                 err, err0, iters)
    e = torch.from_numpy(err).to(c0.dtype)
    return RefineResult(c=torch.from_numpy(arr[2]).to(c0.dtype), pose_error=e,
                        iterations=torch.from_numpy(iters), converged=e <= tol,
                        initial_error=torch.from_numpy(err0).to(c0.dtype))


def gauss_newton(a0: Tensor, M: Tensor, c0: Tensor, T: Tensor, g_target: Tensor, W: Tensor, n_steps: int, *,
                 tol: float = 1e-10, max_iter: int = 10, mu0: float = 1e-9,
                 jacobian: str = "linearized") -> RefineResult:
    """Batched Levenberg-Marquardt on the terminal pose (module docstring).

    Each candidate's grid poses are integrated once: their last pose decides the step, and an
    accepted candidate's poses give the next linearised Jacobian (no second pose sweep).

    Args:
        a0: (B, 6, n+1) normalised coefficients at ``c = 0`` (float64).
        M: (n_c, n+1) linear map: ``a = a0 + c @ M``.
        c0: (B, 6, n_c) start (the network's prediction).
        T: (B,) durations [s].
        g_target: (B, 4, 4) goal poses (relative to the start), re-orthonormalised here
            (``exp(log(.))``: a goal rounded to float32 is a rotation only to float32).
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
    if jacobian == "linearized" and _kernels.serves(c0):
        return _compiled(a0, M, c0, T, g_target, W, n_steps, tol, max_iter, mu0)
    g_inv = se3.inverse(se3.exp(se3.log(g_target, check=False)))
    Winv = metric_inverse(W)
    every = jacobian_stride(n_steps) if jacobian == "linearized" else 1
    grid = jacobian_grid(M, n_steps // every)

    def plan(c: Tensor, idx: Tensor) -> TwistPolynomial:
        return TwistPolynomial.from_normalized(a0[idx] + c @ M, T[idx])

    def residual(c: Tensor, idx: Tensor) -> Tensor:
        return se3.log(g_inv[idx] @ plan(c, idx).end_pose(n_steps), check=False)

    def err(r: Tensor, idx: Tensor) -> Tensor:
        return (r * (W[idx] @ r.unsqueeze(-1)).squeeze(-1)).sum(-1)

    def sweep(c: Tensor, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Grid pose planes and the residual of iterates ``c`` of the problems ``idx``."""
        R, d = integrate.pose_planes(plan(c, idx), n_steps, every=every)
        return R, d, _end_residual(R, d, g_inv[idx])

    def jac(c: Tensor, idx: Tensor, R: Tensor, d: Tensor, r: Tensor) -> Tensor:
        if jacobian == "linearized":
            return _jacobian_planes(R, d, r, T[idx], grid)
        with torch.enable_grad():
            J = jacrev(lambda x: residual(x, idx).sum(0))(c)  # (6, b, 6, n_c)
        return J.permute(1, 0, 2, 3).reshape(len(idx), 6, -1)

    B = c0.shape[0]
    idx = torch.arange(B)  # the problems still iterating, and the grid poses of their iterates:
    c = c0.clone()
    R, d, r = sweep(c, idx)
    e = err(r, idx)
    e0 = e.clone()
    iters = torch.zeros(B, dtype=torch.int64)
    mu = torch.full((B,), mu0, dtype=c.dtype)
    for _ in range(max_iter):
        going = e[idx] > tol
        if not bool(going.any()):
            break
        if not bool(going.all()):  # the active set shrinks: keep the poses of those left
            sel = going.nonzero().squeeze(-1)
            idx, R, d = idx[sel], R.index_select(-1, sel), d.index_select(-1, sel)
        ca, ea, ra = c[idx], e[idx], r[idx]
        J = jac(ca, idx, R, d, ra)
        A = J @ J.transpose(-1, -2) + (mu[idx] * ea)[:, None, None] * Winv[idx]
        step = -(J.transpose(-1, -2) @ torch.linalg.solve(A, ra.unsqueeze(-1))).squeeze(-1)
        cand = ca + step.reshape(ca.shape)
        Rn, dn, rn = sweep(cand, idx)
        e_new = err(rn, idx)
        ok = torch.isfinite(e_new) & (e_new < ea)
        c[idx] = torch.where(ok[:, None, None], cand, ca)
        e[idx] = torch.where(ok, e_new, ea)
        r[idx] = torch.where(ok[:, None], rn, ra)
        R, d = torch.where(ok, Rn, R), torch.where(ok, dn, d)
        mu[idx] = torch.where(ok, mu[idx] * 0.1, mu[idx] * 10.0).clamp(1e-15, 1e6)
        iters[idx] += 1
    return RefineResult(c=c, pose_error=e, iterations=iters, converged=e <= tol, initial_error=e0)
