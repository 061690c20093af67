"""Energy polish (beyond the paper): constrained Gauss-Newton steps that lower ``J_s`` at fixed T.

The network's plan meets the twist boundary data exactly and the terminal pose approximately, but
its energy can be far above the optimum at the same duration (on the frame-dependent metrics
WB/WCB by an order of magnitude: ``docs/results/methods.md``). The reference optimizer closes that
gap in about a second per problem; this module does most of it for a whole batch at once.

``J_s = T sum_q w_q |nabla^{s-1} V(u_q)|_W^2`` on the exact Gauss-Legendre rule of
:meth:`TwistPolynomial.energy` is a sum of squares ``|R(c)|^2`` with
``R_q = sqrt(T w_q) L^T nabla^{s-1} V(u_q)`` (``W = L L^T``), a cubic polynomial in the head
output ``c`` (coefficients ``a = a_0 + c M``, boundary derivatives exact by completion). Each
iteration linearises ``R`` (its exact Jacobian, :func:`residual_jacobian`, from the connection's
bilinear form at the quadrature nodes) and the pose residual ``r(c) = log(gT^-1 g_hat_T(c))`` (the linearised Jacobian of
:mod:`se3gym.generator.refine`) and solves, per problem, the equality-constrained least squares

    min_d |R + J_R d|^2 + mu |d|_D^2   s.t.   r + J_p d = 0

by its KKT system (``D = diag(J_R^T J_R)``, Levenberg-Marquardt damping), followed by a
second-order correction (a minimum-norm step back onto the pose constraint, against the Maratos
effect). A step is kept where the merit ``J + rho |r|_W`` decreases (``rho`` above the multipliers' size, the exact-penalty rule);
otherwise ``mu`` grows 10x for that problem. After the iterations
:func:`se3gym.generator.refine.gauss_newton` (minimum-norm steps, so the energy barely moves)
drives the pose error to the tolerance. Float64 throughout; T is held unless ``a0_of_T`` makes it
a variable (:func:`polish_energy`). With ``limits`` the dynamic-limit excess joins the sum of squares
(:class:`DynPenalty`: ``relu(|xi^(i)_part| / bound - 1)`` at the optimizer's collocation points,
weighted :data:`DYN_WEIGHT` times the start's objective), so the refined plans stay within the
limits (mean ``c_dyn`` 1e-4 to 1e-3 on the benchmark) where the unconstrained polish exceeded them
(0.015 to 0.07) at some cost in objective (a penalty, not the optimizer's exact constraint: stiffer weights kept the
plans even closer to the limits but stalled the iteration further from the optimum).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch
from torch import Tensor

from se3gym.generator.refine import jacobian_grid, pose_jacobian
from se3gym.geometry import se3
from se3gym.geometry.connection import LeviCivita, metric_inverse
from se3gym.trajectory import T_EPS, T_MAX, TwistPolynomial, _kernels, integrate
from se3gym.trajectory.jets import gauss_legendre


MU_MIN, MU_MAX = 1e-12, 1e6  # range of the relative Levenberg-Marquardt damping
DYN_WEIGHT = 10.0  # weight of the dynamic-limit excess c_dyn, relative to the start's objective
DYN_POINTS = 100  # collocation points t_k = k T / M of the limits (the reference optimizer's grid)
MU_CONVERGED = 1e-4  # a step with at most this damping is a Gauss-Newton step (convergence test)
E_OK = 1e-1  # pose error |r|_W^2 an iterate may have and still be returned (the pose refinement after
# the polish converges from the network's own errors, which reach ~0.3; at 1e-2 a short polish of
# some WB/WCB problems never came back that close and returned the network's plan, 109x the optimum)


@dataclass
class PolishResult:
    """Outcome of :func:`polish_energy`.

    Attributes:
        c: (B, 6, n_c) polished coefficients (float64).
        energy: (B,) ``J_s`` at ``c`` (plus ``alpha_t T`` when T is free, plus the weighted limit
            excess with ``limits``): the polished objective.
        initial_energy: (B,) the same at the start.
        iterations: (B,) int64 accepted steps per problem (the result is the accepted iterate of
            lowest objective whose pose error stays within max(10x the start's, E_OK), or the start).
        T: (B,) durations [s] after the polish (the given ones when T is fixed).
        initial_pose_error: (B,) ``|r|_W^2`` at the start (the compiled path and
            :func:`polish_phases` give it; None otherwise).
    """

    c: Tensor
    energy: Tensor
    initial_energy: Tensor
    iterations: Tensor
    T: Tensor | None = None
    initial_pose_error: Tensor | None = None


def _node_derivatives(nodes: Tensor, n1: int, orders: int) -> Tensor:
    """(orders, Q, n+1) ``d^k/du^k u^j`` (k < orders, j <= n) at the points ``nodes`` (Q,) of [0, 1]."""
    k = torch.arange(n1, dtype=nodes.dtype)
    out = []
    for order in range(orders):
        falling = torch.ones(n1, dtype=nodes.dtype)
        for m in range(order):
            falling = falling * (k - m)
        pw = torch.where(k >= order, nodes[:, None] ** (k - order).clamp_min(0), torch.zeros((), dtype=nodes.dtype))
        out.append(pw * falling)
    return torch.stack(out) if out else torch.zeros(0, nodes.shape[0], n1, dtype=nodes.dtype)


class DynPenalty:
    """The dynamic-limit excess as least-squares residuals: ``sqrt(w / M) relu(|x| / bound - 1)``
    for ``x`` the angular and linear parts of ``xi^(i)(t_k)``, i = 0..s-2, at ``t_k = k T / M``;
    their squares sum to ``w c_dyn`` (``Limits.violation``). ``w`` (b,) is a per-problem weight.

    Args:
        limits: :class:`~se3gym.problem.Limits`.
        s: order of the energy; n1: coefficients per twist component (degree + 1); M: points.
    """

    def __init__(self, limits, s: int, n1: int, M: int = DYN_POINTS, dtype: torch.dtype = torch.float64):
        self.orders = list(range(min(s - 1, 2)))
        tau = torch.arange(1, M + 1, dtype=dtype) / M
        self.P = list(_node_derivatives(tau, n1, len(self.orders)))  # (M, n+1) each: d^i/dtau^i of tau^j
        self.bounds = torch.tensor([limits.bounds(i) for i in self.orders], dtype=dtype)  # (orders, 2)
        self.M = M

    def _rates(self, a: Tensor, T: Tensor):
        for n, i in enumerate(self.orders):
            x = torch.einsum("kj,bcj->bkc", self.P[n], a) / T[:, None, None] ** i  # (b, M, 6)
            yield n, i, x

    def residuals(self, a: Tensor, T: Tensor, w: Tensor) -> Tensor:
        """(b, M * orders * 2) residuals of normalised coefficients ``a`` (b, 6, n+1)."""
        out = []
        for n, _, x in self._rates(a, T):
            r = torch.stack((x[..., :3].norm(dim=-1), x[..., 3:].norm(dim=-1)), -1) / self.bounds[n]
            out.append(torch.relu(r - 1.0))  # (b, M, 2)
        if not out:  # s = 1: no rates are limited
            return a.new_zeros(a.shape[0], 0)
        return torch.cat(out, 1).flatten(1) * (w / self.M).sqrt()[:, None]

    def jacobian(self, a: Tensor, T: Tensor, w: Tensor, Mc: Tensor) -> tuple[Tensor, Tensor]:
        """Residuals and their Jacobian (b, rows, 6 n_c) in the head output ``c`` (``a = a0 + c Mc``)."""
        R, J = [], []
        for n, i, x in self._rates(a, T):
            rows, rs = [], []
            for part, bound in ((slice(0, 3), self.bounds[n, 0]), (slice(3, 6), self.bounds[n, 1])):
                xp = x[..., part]
                norm = xp.norm(dim=-1)  # (b, M)
                r = torch.relu(norm / bound - 1.0)
                u = torch.zeros_like(x)
                u[..., part] = torch.where((r > 0)[..., None], xp / norm.clamp_min(1e-300)[..., None] / bound, 0.0)
                rs.append(r)
                rows.append(u)  # (b, M, 6) d r / d x
            R.append(torch.stack(rs, -1))  # (b, M, 2), the layout of residuals()
            Phi = (self.P[n] @ Mc.T) / T[:, None, None] ** i  # (b, M, n_c): d x_comp / d c_comp,n
            U = torch.stack(rows, 2)  # (b, M, 2, 6)
            J.append((U[..., None] * Phi[:, :, None, None, :]).flatten(-2))  # (b, M, 2, 6 n_c)
        if not R:  # s = 1: no rates are limited
            return a.new_zeros(a.shape[0], 0), a.new_zeros(a.shape[0], 0, 6 * Mc.shape[0])
        scale = (w / self.M).sqrt()
        R, J = torch.cat(R, 1).flatten(1), torch.cat(J, 1).flatten(1, 2)
        return R * scale[:, None], J * scale[:, None, None]


def _residuals(a: Tensor, T: Tensor, L: Tensor, s: int, nodes: Tensor, sw: Tensor) -> Tensor:
    """(..., Q*6) ``R`` of normalised coefficients ``a`` (..., 6, n+1), durations ``T`` (...) and
    Cholesky factors ``L`` (..., 6, 6) of W (the metric itself is ``L L^T``)."""
    W = L @ L.transpose(-1, -2)
    poly = TwistPolynomial.from_normalized(a, T)
    D = poly.covariant_derivatives(W, s - 1, tau=nodes)[..., s - 1, :, :]  # (..., Q, 6)
    R = (D.unsqueeze(-2) @ L.unsqueeze(-3)).squeeze(-2)  # rows: L^T x  (x^T L)
    return (R * (sw * T[..., None].sqrt())[..., None]).flatten(-2)


def christoffel(W: Tensor) -> Tensor:
    """(b, 6, 6, 6) ``Gamma`` with ``(nabla_x y)_i = Gamma_ijk x_j y_k`` for metrics (b, 6, 6)."""
    eye = torch.eye(6, dtype=W.dtype)
    conn = LeviCivita(W[:, None, None], check=False)
    b = W.shape[0]
    x = eye[:, None, :].expand(b, 6, 6, 6)  # [j, k] -> e_j
    y = eye[None, :, :].expand(b, 6, 6, 6)  # [j, k] -> e_k
    return conn(x, y).permute(0, 3, 1, 2)  # (b, j, k, i) -> (b, i, j, k)


def residual_jacobian(a: Tensor, T: Tensor, L: Tensor, s: int, M: Tensor, nodes: Tensor,
                      sw: Tensor, gamma: Tensor) -> tuple[Tensor, Tensor]:
    """``R`` (b, Q*6) and its exact Jacobian (b, Q*6, 6 n_c) in the head output ``c``.

    With ``D1 = V' + nabla_V V`` and ``D2 = D1' + nabla_V D1`` (``nabla^2 V``), the variation under
    ``dV`` is linear in ``(dV, dV', dV'')``: ``dD1 = dV' + H_V dV + G_V dV`` and
    ``dD2 = dV'' + (H_V + 2 G_V) dV' + (H_V' + G_V' + H_D1 + G_V H_V + G_V G_V) dV``, with
    ``G_x y = nabla_x y`` and ``H_x y = nabla_y x`` (from the Christoffel array ``gamma`` of
    :func:`christoffel`). A free direction ``(i, j)`` of ``c`` moves the twist by ``e_i phi_j(u)``,
    ``phi = u^k M^T`` (derivatives ``phi'/T``, ``phi''/T^2``).
    """
    poly = TwistPolynomial.from_normalized(a, T)
    V = [poly.twist(tau=nodes, order=k).contiguous() for k in range(s)]  # (b, Q, 6) each (batched products below)
    eye = torch.eye(6, dtype=a.dtype)

    # G(x)_qik = gamma_ijk x_qj and H(x)_qij = gamma_ijk x_qk as batched products with contiguous
    # (b, 6, 36) layouts of gamma (einsum's own layouts made bmm copy every (Q, 6) matrix)
    g_j = gamma.permute(0, 2, 1, 3).reshape(-1, 6, 36)  # [b, j, (i, k)]
    g_k = gamma.permute(0, 3, 1, 2).reshape(-1, 6, 36)  # [b, k, (i, j)]

    def G(x):
        return torch.bmm(x, g_j).unflatten(-1, (6, 6))

    def H(x):
        return torch.bmm(x, g_k).unflatten(-1, (6, 6))

    def nab(x, y):
        return torch.einsum("bqik,bqk->bqi", G(x), y)

    if s == 1:
        D, coef = V[0], [eye.expand(V[0].shape + (6,))]
    else:
        G0, H0 = G(V[0]), H(V[0])
        D1 = V[1] + torch.einsum("bqik,bqk->bqi", G0, V[0])
        if s == 2:
            D, coef = D1, [H0 + G0, eye.expand(G0.shape)]
        else:
            D = V[2] + nab(V[1], V[0]) + torch.einsum("bqik,bqk->bqi", G0, V[1] + D1)
            coef = [H(V[1]) + G(V[1]) + H(D1) + G0 @ H0 + G0 @ G0, H0 + 2.0 * G0, eye.expand(G0.shape)]
    powers = _node_derivatives(nodes, M.shape[1], len(coef))  # (orders, Q, n+1)
    scale = sw[None, :] * T[:, None].sqrt()  # (b, Q)
    LT = L.transpose(-1, -2)[:, None]  # (b, 1, 6, 6)
    A, Phi = [], []
    for order, Ao in enumerate(coef):  # Ao (b, Q, 6, 6) acts on d^order V / dt^order
        Phi.append(powers[order] @ M.T / T[:, None, None] ** order)  # (b, Q, n_c)
        A.append(LT @ Ao)
    J = torch.einsum("rbqoi,rbqn->bqoin", torch.stack(A), torch.stack(Phi)) * scale[..., None, None, None]
    R = (LT @ D.unsqueeze(-1)).squeeze(-1) * scale[..., None]  # (b, Q, 6)
    b, Q = R.shape[:2]
    return R.reshape(b, Q * 6), J.reshape(b, Q * 6, -1)


class _PolishProblem:
    """The problems of one :func:`polish_energy` call and the named steps of its iteration: the
    plan's coefficients, the pose and energy residuals, the merit, the constrained Gauss-Newton
    (KKT) step and the corrected candidate. ``dyn``/``w_dyn`` hold the limit penalty once set."""

    h_t = 1e-5  # central-difference step in log T

    def __init__(self, a0, M, g_target, W, s, n_steps, a0_of_T, alpha_t):
        self.a0, self.M, self.W, self.s, self.n_steps = a0, M, W, s, n_steps
        self.a0_of_T, self.free_T, self.alpha_t = a0_of_T, a0_of_T is not None, alpha_t
        self.nv = 6 * M.shape[0]
        self.nx = self.nv + int(self.free_T)
        self.nodes, weights = gauss_legendre(s * (M.shape[1] - 1) + 1, torch.float64)
        self.sw = weights.sqrt()
        self.L = torch.linalg.cholesky(W)
        self.gamma = christoffel(W)
        self.Winv = metric_inverse(W)
        # the goal re-orthonormalised (a float32 goal is a rotation only to float32), as the pose
        # refinement does
        self.g_inv = se3.inverse(se3.exp(se3.log(g_target, check=False)))
        self.grid = jacobian_grid(M, n_steps)
        self.dyn, self.w_dyn = None, None

    def base(self, Tv: Tensor, idx: Tensor) -> Tensor:
        """The coefficients at ``c = 0`` of the problems ``idx`` (they follow T when T is free)."""
        return self.a0_of_T(Tv, idx) if self.free_T else self.a0[idx]

    def pose_res(self, c: Tensor, Tv: Tensor, idx: Tensor) -> Tensor:
        return pose_jacobian(self.base(Tv, idx) + c @ self.M, Tv, self.g_inv[idx], self.n_steps, self.M,
                             with_jacobian=False)[0]

    def residuals(self, a: Tensor, Tv: Tensor, idx: Tensor) -> Tensor:
        """Energy residuals, then the limit excess (with limits)."""
        R = _residuals(a, Tv, self.L[idx], self.s, self.nodes, self.sw)
        return R if self.dyn is None else torch.cat((R, self.dyn.residuals(a, Tv, self.w_dyn[idx])), -1)

    def objective(self, c: Tensor, Tv: Tensor, idx: Tensor) -> Tensor:
        return (self.residuals(self.base(Tv, idx) + c @ self.M, Tv, idx).square().sum(-1)
                + self.alpha_t * Tv * self.free_T)

    def merit(self, c: Tensor, Tv: Tensor, rho: Tensor, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(merit, objective, |r|_W^2) of the problems ``idx``."""
        J = self.objective(c, Tv, idx)
        r = self.pose_res(c, Tv, idx)
        e = (r * (self.W[idx] @ r.unsqueeze(-1)).squeeze(-1)).sum(-1).clamp_min(0)
        return J + rho * e.sqrt(), J, e

    def kkt_step(self, ci: Tensor, Ti: Tensor, mui: Tensor, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The damped constrained Gauss-Newton step of the problems ``idx``: (step (b, nx), pose
        multipliers (b, 6), pose Jacobian (b, 6, nx))."""
        f64, nv, nx, b = torch.float64, self.nv, self.nx, idx.numel()
        a = self.base(Ti, idx) + ci @ self.M
        R0, JR = residual_jacobian(a, Ti, self.L[idx], self.s, self.M, self.nodes, self.sw, self.gamma[idx])
        if self.dyn is not None:
            Rd, Jd = self.dyn.jacobian(a, Ti, self.w_dyn[idx], self.M)
            R0, JR = torch.cat((R0, Rd), 1), torch.cat((JR, Jd), 1)
        r, Jp = pose_jacobian(a, Ti, self.g_inv[idx], self.n_steps, self.M, grid=self.grid)  # (b, 6), (b, 6, nv)
        if self.free_T:  # log T column by central differences; the time term as one more residual
            h_t = self.h_t
            Tp, Tm = Ti * math.exp(h_t), Ti * math.exp(-h_t)
            dR = (self.residuals(self.base(Tp, idx) + ci @ self.M, Tp, idx)
                  - self.residuals(self.base(Tm, idx) + ci @ self.M, Tm, idx)) / (2 * h_t)
            dr = (self.pose_res(ci, Tp, idx) - self.pose_res(ci, Tm, idx)) / (2 * h_t)
            rt = (self.alpha_t * Ti).sqrt()
            JR = torch.cat((torch.cat((JR, dR[..., None]), -1),
                            torch.cat((torch.zeros(b, 1, nv, dtype=f64), 0.5 * rt[:, None, None]), -1)), 1)
            R0 = torch.cat((R0, rt[:, None]), -1)
            Jp = torch.cat((Jp, dr[..., None]), -1)
        H = JR.transpose(-1, -2) @ JR
        g = (JR.transpose(-1, -2) @ R0.unsqueeze(-1)).squeeze(-1)
        dH = torch.diagonal(H, dim1=-2, dim2=-1).clamp_min(1e-12 * H.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True))
        K = torch.zeros(b, nx + 6, nx + 6, dtype=f64)
        K[:, :nx, :nx] = H + (mui[:, None] * dH).diag_embed()
        K[:, :nx, nx:] = Jp.transpose(-1, -2)
        K[:, nx:, :nx] = Jp
        sol = torch.linalg.solve(K, torch.cat((-g, -r), -1).unsqueeze(-1)).squeeze(-1)
        return sol[:, :nx], sol[:, nx:], Jp

    def candidate(self, ci: Tensor, Ti: Tensor, step: Tensor, Jp: Tensor, idx: Tensor, lo: float,
                  hi: float) -> tuple[Tensor, Tensor]:
        """The step's candidate (c, T): T changes by at most 30 % inside its bounds, and a
        second-order correction (against the Maratos effect: a minimum-norm step in c back onto the
        pose constraint with the current Jacobian) lets the merit see the curvature of r."""
        nv = self.nv
        cand = ci + step[:, :nv].reshape(ci.shape)
        T_c = Ti
        if self.free_T:
            T_c = torch.exp((Ti.log() + step[:, nv].clamp(-0.3, 0.3)).clamp(lo, hi))
        Jc = Jp[..., :nv]
        soc = Jc.transpose(-1, -2) @ torch.linalg.solve(Jc @ Jc.transpose(-1, -2),
                                                        self.pose_res(cand, T_c, idx).unsqueeze(-1))
        return cand - soc.squeeze(-1).reshape(ci.shape), T_c


def polish_energy(a0: Tensor, M: Tensor, c0: Tensor, T: Tensor, g_target: Tensor, W: Tensor, s: int,
                  n_steps: int, *, iterations: int = 4, mu0: float = 1e-6, a0_of_T=None,
                  alpha_t: float = 0.0, T_bounds: tuple[float, float] = (T_EPS, T_MAX),
                  rtol: float = 0.0, limits=None, dyn_weight: float = DYN_WEIGHT,
                  dyn_points: int = DYN_POINTS) -> PolishResult:
    """Batched constrained Gauss-Newton on ``J_s`` with the terminal pose held (module docstring).

    Args:
        a0: (B, 6, n+1) normalised coefficients at ``c = 0`` (float64).
        M: (n_c, n+1) linear map, ``a = a0 + c @ M``.
        c0: (B, 6, n_c) start (the network's prediction).
        T: (B,) durations [s] (fixed).
        g_target: (B, 4, 4) goal poses (relative to the start), re-orthonormalised here
            (``exp(log(.))``).
        W: (B, 6, 6) metrics.
        s: order of the energy.
        n_steps: Magnus-4 steps of the pose constraint.
        iterations: most constrained Gauss-Newton iterations per problem.
        mu0: initial relative damping.
        a0_of_T: with the duration free, the map ``(T (b,), idx (b,) long) -> a0 (b, 6, n+1)`` of
            the problems ``idx`` (the completed boundary part depends on T); then ``log T`` is a
            variable too and the objective is ``J_s + alpha_t T`` (``alpha_t T`` as the residual
            ``sqrt(alpha_t T)``; its T-derivatives by central differences in ``log T``). None: T fixed.
        alpha_t: time weight [energy units / s] (free T only).
        T_bounds: ``(T_min, T_max)`` [s] of a free T.
        rtol: a problem stops once an undamped step (relative damping <= :data:`MU_CONVERGED`) near
            the pose constraint lowers its merit by less than ``rtol`` relative, once a rejected
            candidate's merit is within ``rtol`` of the current one near the pose constraint (more
            damping would only shrink the steps), or once no step is accepted at the largest damping; the
            others go on (only the active problems are computed). 0: every problem runs
            ``iterations`` steps unless stuck.
        limits: dynamic limits (:class:`~se3gym.problem.Limits`) to respect, as the penalty
            ``dyn_weight * o_0 * c_dyn`` on ``dyn_points`` points (:class:`DynPenalty`; ``o_0`` the
            start's objective, so the weight is relative); None: no limits.

    Returns:
        :class:`PolishResult` (the pose is *not* yet refined to tolerance: run ``gauss_newton``).
    """
    if limits is not None:
        _check_dyn(dyn_weight, dyn_points)
    _check_shapes(a0, M, c0, T, g_target, W, a0_of_T)
    if _kernels.serves(a0, M, c0, T, g_target, W) and (a0_of_T is None or hasattr(a0_of_T, "laurent")):
        return _compiled(a0, M, c0, T, g_target, W, s, n_steps, [limits], [int(iterations)], mu0, a0_of_T, alpha_t,
                         T_bounds, rtol, dyn_weight, dyn_points)
    prob = _PolishProblem(a0, M, g_target, W, s, n_steps, a0_of_T, alpha_t)
    B, f64 = c0.shape[0], torch.float64
    lo, hi = math.log(T_bounds[0]), math.log(T_bounds[1])
    everyone = torch.arange(B)
    c, T = c0.clone(), T.clone()
    if limits is not None:  # the penalty weight, relative to the start's objective
        o0 = prob.objective(c, T, everyone)  # (no limits yet: the start's plain objective)
        prob.dyn, prob.w_dyn = DynPenalty(limits, s, M.shape[1], int(dyn_points)), dyn_weight * o0.clamp_min(1e-12)
    _, J0, e0 = prob.merit(c, T, torch.zeros(B, dtype=f64), everyone)
    J, e = J0.clone(), e0.clone()  # objective and pose error of the current iterate
    # the best iterate near the pose constraint (the exact-penalty weight is only estimated from the
    # multipliers, so an accepted step can trade pose error for energy): what is returned
    e_ok = torch.maximum(10.0 * e0, torch.full_like(e0, E_OK))
    best_c, best_T, best_J = c.clone(), T.clone(), J0.clone()
    mu = torch.full((B,), mu0, dtype=f64)
    rho = torch.zeros(B, dtype=f64)
    iters = torch.zeros(B, dtype=torch.int64)
    active = torch.ones(B, dtype=torch.bool)
    for _ in range(iterations):
        idx = active.nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        ci, Ti, mui = c[idx], T[idx], mu[idx]
        step, lam, Jp = prob.kkt_step(ci, Ti, mui, idx)
        # exact-penalty weight: above the multipliers' size in the W^-1 norm (dual to |r|_W)
        lam_w = (lam * (prob.Winv[idx] @ lam.unsqueeze(-1)).squeeze(-1)).sum(-1).clamp_min(0).sqrt()
        rhoi = torch.maximum(rho[idx], 2.0 * lam_w)
        m_old = J[idx] + rhoi * e[idx].sqrt()  # the merit at the current iterate, with the updated weight
        cand, T_c = prob.candidate(ci, Ti, step, Jp, idx, lo, hi)
        m_new, J_new, e_new = prob.merit(cand, T_c, rhoi, idx)
        ok = torch.isfinite(m_new) & (m_new < m_old)
        c[idx] = torch.where(ok[:, None, None], cand, ci)
        T[idx] = torch.where(ok, T_c, Ti)
        J[idx] = torch.where(ok, J_new, J[idx])
        e[idx] = torch.where(ok, e_new, e[idx])
        rho[idx] = rhoi
        better = ok & (J_new < best_J[idx]) & (e_new <= e_ok[idx])
        best_c[idx] = torch.where(better[:, None, None], cand, best_c[idx])
        best_T[idx] = torch.where(better, T_c, best_T[idx])
        best_J[idx] = torch.where(better, J_new, best_J[idx])
        mu[idx] = torch.where(ok, mui * 0.1, mui * 10.0).clamp(MU_MIN, MU_MAX)
        iters[idx] += ok.long()
        if rtol > 0:
            small = ok & (mui <= MU_CONVERGED) & (e_new <= e_ok[idx]) & (m_old - m_new <= rtol * m_new.abs())
            # stuck: no step at the largest damping, or, near the pose constraint, a rejected candidate
            # within rtol of the merit (no progress the stopping rule would count is left: more damping
            # only shrinks the steps; before, a converged problem spent its budget raising the damping)
            flat = (e[idx] <= e_ok[idx]) & ((m_new - m_old).abs() <= rtol * m_old.abs())
            stuck = ~ok & ((mui >= MU_MAX) | flat)
            active[idx] = ~(small | stuck)
    return PolishResult(c=best_c, energy=best_J, initial_energy=J0, iterations=iters, T=best_T)


def _check_dyn(dyn_weight: float, dyn_points: int) -> None:
    if not (dyn_weight > 0 and math.isfinite(dyn_weight)) or int(dyn_points) < 1:
        raise ValueError(f"dyn_weight must be > 0 and dyn_points >= 1, got {dyn_weight!r}, {dyn_points!r}")


def _check_shapes(a0, M, c0, T, g_target, W, a0_of_T) -> None:
    """The polish's arrays agree (the compiled kernel trusts them): ``ValueError`` naming the first that does not."""
    n_c, n1 = M.shape
    B = c0.shape[0]
    want = {"c0": (c0, (B, 6, n_c)), "a0": (a0, (B, 6, n1)), "T": (T, (B,)), "g_target": (g_target, (B, 4, 4)),
            "W": (W, (B, 6, 6))}
    if a0_of_T is not None and hasattr(a0_of_T, "laurent"):
        want["a0_of_T's Laurent coefficients"] = (a0_of_T.laurent[1], (len(a0_of_T.laurent[0]), B, 6, n1))
    for name, (x, shape) in want.items():
        if tuple(x.shape) != shape:
            raise ValueError(f"{name} must have shape {shape} (batch {B}, M {tuple(M.shape)}), got {tuple(x.shape)}")


_STATIC: dict = {}  # the compiled polish's per-model arrays, by (M, s, n_steps, limits, points)


def _static_arrays(M: Tensor, s: int, n_steps: int, limits, dyn_points: int) -> tuple:
    """The arrays of :func:`._polish_kernel.polish_kernel` that depend only on the model (its
    completion map ``M``, order, integrator steps, limits): node powers, quadrature, limit grid,
    Magnus node powers and the pose Jacobian's weighted basis; cached (a handful of models)."""
    import numpy as np

    f64 = torch.float64
    M = M.detach().to(f64).cpu().clone()  # a copy: the cache must not see a caller's later in-place change
    key = (M.numpy().tobytes(), tuple(M.shape), int(s), int(n_steps), None if limits is None else repr(limits),
           int(dyn_points))
    hit = _STATIC.get(key)
    if hit is not None:
        return hit
    n1 = M.shape[1]
    nodes, weights = gauss_legendre(s * (n1 - 1) + 1, f64)
    Pk = _node_derivatives(nodes, n1, s)
    if limits is not None:
        dyn = DynPenalty(limits, s, n1, int(dyn_points))
        Pd = torch.stack(dyn.P) if dyn.P else torch.zeros(0, dyn.M, n1, dtype=f64)
        bounds = dyn.bounds.reshape(-1, 2)
    else:
        Pd, bounds = torch.zeros(0, 1, n1, dtype=f64), torch.ones(0, 2, dtype=f64)
    phi, wq = jacobian_grid(M, n_steps)
    PkT, PMkT = Pk.transpose(1, 2), (Pk @ M.T).transpose(1, 2)  # node axis last
    out = tuple(np.ascontiguousarray(x.numpy()) for x in (M, PkT, PMkT, weights.sqrt(), Pd, Pd @ M.T, bounds))
    out = out + (integrate._node_powers_T(n1, n_steps), np.ascontiguousarray((wq[:, None] * phi).numpy()))
    if len(_STATIC) >= 16:
        _STATIC.clear()
    _STATIC[key] = out
    return out


def _problem_arrays(W: Tensor, g_target: Tensor) -> tuple:
    """Per-problem float64 arrays of the compiled polish: the goals, W, W^-1, its Cholesky factor
    and the Christoffel array."""
    import numpy as np

    f64 = torch.float64
    W = W.detach().to(f64)
    Wn = W.numpy()
    gi = g_target.detach().to(f64).numpy()
    return tuple(np.ascontiguousarray(x) for x in (gi, Wn, metric_inverse(W).numpy(), np.linalg.cholesky(Wn),
                                                     christoffel(W).numpy()))


def polish_phases(a0: Tensor, M: Tensor, c0: Tensor, T: Tensor, g_target: Tensor, W: Tensor, s: int,
                  n_steps: int, phases, *, iterations: int | tuple[int, ...] = 4, mu0: float = 1e-6, a0_of_T=None,
                  alpha_t: float = 0.0, T_bounds: tuple[float, float] = (T_EPS, T_MAX), rtol: float = 0.0,
                  dyn_weight: float = DYN_WEIGHT, dyn_points: int = DYN_POINTS) -> PolishResult:
    """:func:`polish_energy` once per entry of ``phases`` (each ``None`` or the :class:`~se3gym.problem.Limits`
    of that phase), each phase from the last one's result (``a0`` follows a free T exactly).

    The compiled kernel runs all phases in one pass per problem (:mod:`._polish_kernel`; every
    limited phase must have the same limits). ``iterations``: each phase's budget, or one per phase; the result's
    ``iterations`` are summed over the phases, ``initial_energy`` is the first phase's start,
    ``initial_pose_error`` the start's ``|r|_W^2``.
    """
    phases = list(phases)
    if not phases:
        raise ValueError("phases must name at least one phase (None or Limits)")
    budgets = [iterations] * len(phases) if isinstance(iterations, numbers.Integral) else list(iterations)
    if len(budgets) != len(phases) or any(not isinstance(k, numbers.Integral) or isinstance(k, bool) or k < 0
                                          for k in budgets):
        raise ValueError(f"iterations must be an int >= 0 or one per phase, got {iterations!r} "
                         f"for {len(phases)} phases")
    _check_shapes(a0, M, c0, T, g_target, W, a0_of_T)
    limited = [p for p in phases if p is not None]
    if any(p != limited[0] for p in limited):
        raise ValueError(f"every limited phase must have the same limits, got {limited!r}")
    if limited:
        _check_dyn(dyn_weight, dyn_points)
    if _kernels.serves(a0, M, c0, T, g_target, W) and (a0_of_T is None or hasattr(a0_of_T, "laurent")):
        return _compiled(a0, M, c0, T, g_target, W, s, n_steps, phases, [int(k) for k in budgets], mu0, a0_of_T, alpha_t,
                         T_bounds, rtol, dyn_weight, dyn_points)
    from se3gym.trajectory import pose_error

    g_ro = se3.exp(se3.log(g_target, check=False))  # as the polish sees it
    e0 = pose_error(TwistPolynomial.from_normalized(a0 + c0 @ M, T).end_pose(n_steps), g_ro, W)
    c, Tv, iters, first = c0, T, None, None
    for limits, budget in zip(phases, budgets):
        pol = polish_energy(a0, M, c, Tv, g_target, W, s, n_steps, iterations=budget, mu0=mu0,
                            a0_of_T=a0_of_T, alpha_t=alpha_t, T_bounds=T_bounds, rtol=rtol, limits=limits,
                            dyn_weight=dyn_weight, dyn_points=dyn_points)
        c, iters = pol.c, pol.iterations if iters is None else iters + pol.iterations
        first = pol.initial_energy if first is None else first
        if a0_of_T is not None:
            Tv = pol.T
            a0 = getattr(a0_of_T, "exact", a0_of_T)(Tv)
    return PolishResult(c=c, energy=pol.energy, initial_energy=first, iterations=iters, T=Tv,
                        initial_pose_error=e0)


def _compiled(a0, M, c0, T, g_target, W, s, n_steps, phases, iterations, mu0, a0_of_T, alpha_t, T_bounds, rtol,
              dyn_weight, dyn_points) -> PolishResult:
    """:func:`polish_phases` by the compiled per-problem loop (:mod:`._polish_kernel`)."""
    import numpy as np

    from se3gym.generator._polish_kernel import polish_kernel

    f64 = torch.float64
    B = c0.shape[0]
    limits = next((p for p in phases if p is not None), None)
    Mn, PkT, PMkT, sw, Pd, PMd, bounds, VT, wphi = _static_arrays(M, s, n_steps, limits, dyn_points)
    if a0_of_T is None:
        powers, A = torch.zeros(1, dtype=f64), a0.detach().to(f64)[:, None]
    else:
        powers, A = a0_of_T.laurent
        A = A.permute(1, 0, 2, 3)
    gi, Wn, Winv, L, gamma = _problem_arrays(W, g_target)
    c = np.ascontiguousarray(c0.detach().to(f64).numpy())
    Tn = np.ascontiguousarray(T.detach().to(f64).numpy())
    c_out, T_out = np.empty((B, 6, Mn.shape[0])), np.empty(B)
    J_out, J0_out, E0_out, iters = np.empty(B), np.empty(B), np.empty(B), np.zeros(B, dtype=np.int64)
    flags = np.array([p is not None for p in phases], dtype=np.int64)
    _kernels.run(polish_kernel, B, np.ascontiguousarray(A.numpy()), powers.numpy(), Mn, c, Tn, gi, Wn, Winv, L,
                 gamma, PkT, PMkT, sw, Pd, PMd, bounds, VT, wphi, int(s), a0_of_T is not None, float(alpha_t),
                 _PolishProblem.h_t, flags, float(dyn_weight), math.log(T_bounds[0]), math.log(T_bounds[1]),
                 np.array(iterations, dtype=np.int64), float(mu0), float(rtol), E_OK, MU_MIN, MU_MAX, MU_CONVERGED,
                 c_out, T_out, J_out, J0_out, E0_out, iters)
    return PolishResult(c=torch.from_numpy(c_out), energy=torch.from_numpy(J_out),  # (a fixed T comes back as given)
                        initial_energy=torch.from_numpy(J0_out), iterations=torch.from_numpy(iters),
                        T=torch.from_numpy(T_out),
                        initial_pose_error=torch.from_numpy(E0_out))
