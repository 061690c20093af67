"""Energy polish (beyond the paper): constrained Gauss-Newton steps that lower ``J_s`` at fixed T.

The network's plan meets the twist boundary data exactly and the terminal pose approximately, but
its energy can be far above the optimum at the same duration (on the frame-dependent metrics
WB/WCB by an order of magnitude: ``docs/results/methods.md``). The reference optimizer closes that
gap in about a second per problem; this module does most of it for a whole batch at once.

``J_s = T sum_q w_q |nabla^{s-1} V(u_q)|_W^2`` on the exact Gauss-Legendre rule of
:meth:`TwistPolynomial.energy` is a sum of squares ``|R(c)|^2`` with
``R_q = sqrt(T w_q) L^T nabla^{s-1} V(u_q)`` (``W = L L^T``), a cubic polynomial in the head
output ``c`` (coefficients ``a = a_0 + c M``, boundary derivatives exact by completion). Each
iteration linearises ``R`` (forward differences in the ``6 n_c`` free directions, one batched
jet evaluation) and the pose residual ``r(c) = log(gT^-1 g_hat_T(c))`` (the linearised Jacobian of
:mod:`se3gym.generator.refine`) and solves, per problem, the equality-constrained least squares

    min_d |R + J_R d|^2 + mu |d|_D^2   s.t.   r + J_p d = 0

by its KKT system (``D = diag(J_R^T J_R)``, Levenberg-Marquardt damping), followed by a
second-order correction (a minimum-norm step back onto the pose constraint, against the Maratos
effect). A step is kept where the merit ``J + rho |r|_W`` decreases (``rho`` above the multipliers' size, the exact-penalty rule);
otherwise ``mu`` grows 10x for that problem. After the iterations
:func:`se3gym.generator.refine.gauss_newton` (minimum-norm steps, so the energy barely moves)
drives the pose error to the tolerance. Float64 throughout; T is not changed.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from se3gym.generator.refine import pose_jacobian
from se3gym.trajectory import TwistPolynomial
from se3gym.trajectory.jets import gauss_legendre


@dataclass
class PolishResult:
    """Outcome of :func:`polish_energy`.

    Attributes:
        c: (B, 6, n_c) polished coefficients (float64).
        energy: (B,) ``J_s`` at ``c``.
        initial_energy: (B,) ``J_s`` at the start.
        iterations: (B,) int64 accepted steps per problem.
    """

    c: Tensor
    energy: Tensor
    initial_energy: Tensor
    iterations: Tensor


def _residuals(a: Tensor, T: Tensor, L: Tensor, s: int, nodes: Tensor, sw: Tensor) -> Tensor:
    """(..., Q*6) ``R`` of normalised coefficients ``a`` (..., 6, n+1), durations ``T`` (...) and
    Cholesky factors ``L`` (..., 6, 6) of W (the metric itself is ``L L^T``)."""
    W = L @ L.transpose(-1, -2)
    poly = TwistPolynomial.from_normalized(a, T)
    D = poly.covariant_derivatives(W, s - 1, tau=nodes)[..., s - 1, :, :]  # (..., Q, 6)
    R = (D.unsqueeze(-2) @ L.unsqueeze(-3)).squeeze(-2)  # rows: L^T x  (x^T L)
    return (R * (sw * T[..., None].sqrt())[..., None]).flatten(-2)


def polish_energy(a0: Tensor, M: Tensor, c0: Tensor, T: Tensor, g_target: Tensor, W: Tensor, s: int,
                  n_steps: int, *, iterations: int = 4, mu0: float = 1e-6, fd_step: float = 1e-6) -> PolishResult:
    """Batched constrained Gauss-Newton on ``J_s`` with the terminal pose held (module docstring).

    Args:
        a0: (B, 6, n+1) normalised coefficients at ``c = 0`` (float64).
        M: (n_c, n+1) linear map, ``a = a0 + c @ M``.
        c0: (B, 6, n_c) start (the network's prediction).
        T: (B,) durations [s] (fixed).
        g_target: (B, 4, 4) goal poses (relative to the start).
        W: (B, 6, 6) metrics.
        s: order of the energy.
        n_steps: Magnus-4 steps of the pose constraint.
        iterations: constrained Gauss-Newton iterations.
        mu0: initial relative damping.
        fd_step: relative forward-difference step of the residual Jacobian.

    Returns:
        :class:`PolishResult` (the pose is *not* yet refined to tolerance: run ``gauss_newton``).
    """
    B, _, n_c = c0.shape
    nv = 6 * n_c
    f64 = torch.float64
    nodes, weights = gauss_legendre(s * (M.shape[1] - 1) + 1, f64)
    sw = weights.sqrt()
    L = torch.linalg.cholesky(W)
    Wn = W
    g_inv = torch.linalg.inv(g_target)
    eye_v = torch.eye(nv, dtype=f64)

    def resid(c: Tensor, idx: Tensor) -> Tensor:
        return _residuals(a0[idx] + c @ M, T[idx], L[idx], s, nodes, sw)

    def merit(c: Tensor, idx: Tensor, rho: Tensor) -> tuple[Tensor, Tensor]:
        J = resid(c, idx).square().sum(-1)
        r, _ = pose_jacobian(a0[idx] + c @ M, T[idx], g_inv[idx], n_steps, M, with_jacobian=False)
        rw = (r * (Wn[idx] @ r.unsqueeze(-1)).squeeze(-1)).sum(-1).clamp_min(0).sqrt()
        return J + rho * rw, J

    every = torch.arange(B)
    c = c0.clone()
    R = resid(c, every)
    J0 = R.square().sum(-1)
    J = J0.clone()
    mu = torch.full((B,), mu0, dtype=f64)
    rho = torch.zeros(B, dtype=f64)
    iters = torch.zeros(B, dtype=torch.int64)
    # the free directions, as perturbations of a: (nv, 6, n+1) = e_(i, j) M_j
    basis = torch.zeros(nv, 6, n_c, dtype=f64)
    basis.view(nv, nv)[:] = eye_v
    dirs_a = basis @ M  # (nv, 6, n+1)
    for _ in range(iterations):
        idx = every
        ca = c[idx]
        h = fd_step * (1.0 + ca.abs().amax((-1, -2)))  # (b,)
        a = a0[idx] + ca @ M
        a_pert = a[:, None] + h[:, None, None, None] * dirs_a  # (b, nv, 6, n+1)
        R0 = resid(ca, idx)
        Rp = _residuals(a_pert, T[idx][:, None].expand(-1, nv), L[idx][:, None].expand(-1, nv, 6, 6), s, nodes, sw)
        JR = ((Rp - R0[:, None]) / h[:, None, None]).transpose(-1, -2)  # (b, m, nv)
        r, Jp = pose_jacobian(a, T[idx], g_inv[idx], n_steps, M)  # (b, 6), (b, 6, nv)
        H = JR.transpose(-1, -2) @ JR
        g = (JR.transpose(-1, -2) @ R0.unsqueeze(-1)).squeeze(-1)
        dH = torch.diagonal(H, dim1=-2, dim2=-1).clamp_min(1e-12 * H.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True))
        K = torch.zeros(len(idx), nv + 6, nv + 6, dtype=f64)
        K[:, :nv, :nv] = H + (mu[idx, None] * dH).diag_embed()
        K[:, :nv, nv:] = Jp.transpose(-1, -2)
        K[:, nv:, :nv] = Jp
        rhs = torch.cat((-g, -r), -1)
        sol = torch.linalg.solve(K, rhs.unsqueeze(-1)).squeeze(-1)
        step, lam = sol[:, :nv], sol[:, nv:]
        # exact-penalty weight: above the multipliers' size in the W^-1 norm of r's dual
        Winv = torch.linalg.inv(Wn[idx])
        lam_w = (lam * (Winv @ lam.unsqueeze(-1)).squeeze(-1)).sum(-1).clamp_min(0).sqrt()
        rho[idx] = torch.maximum(rho[idx], 2.0 * lam_w)
        m_old, _ = merit(ca, idx, rho[idx])
        cand = ca + step.reshape(ca.shape)
        # second-order correction (against the Maratos effect): a minimum-norm step back onto the
        # pose constraint with the current Jacobian, so the merit sees the curvature of r
        r_c, _ = pose_jacobian(a0[idx] + cand @ M, T[idx], g_inv[idx], n_steps, M, with_jacobian=False)
        soc = Jp.transpose(-1, -2) @ torch.linalg.solve(Jp @ Jp.transpose(-1, -2), r_c.unsqueeze(-1))
        cand = cand - soc.squeeze(-1).reshape(ca.shape)
        m_new, J_new = merit(cand, idx, rho[idx])
        ok = torch.isfinite(m_new) & (m_new < m_old)
        c[idx] = torch.where(ok[:, None, None], cand, ca)
        J[idx] = torch.where(ok, J_new, J[idx])
        mu[idx] = torch.where(ok, mu[idx] * 0.1, mu[idx] * 10.0).clamp(1e-12, 1e6)
        iters[idx] += ok.long()
    return PolishResult(c=c, energy=J, initial_energy=J0, iterations=iters)
