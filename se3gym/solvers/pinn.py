"""BVP-NN: a per-instance physics-informed network (paper, Benchmark Comparison).

On normalised time ``u = t / T`` the twist is ``xi(t) = xi_u(t / T) / T`` (so ``E_s`` in u-time
is ``T^(2s) E_s``), with ``xi_u(u) = base_u(u) + (u (1-u))^(s-1) MLP(u)``: the base is the
initial plan (the same start as BVP-Opt) and carries the twist boundary data, which the factor
keeps exact (hard constraints), and a small tanh MLP (last layer zero at the start) is trained,
one network per problem, on

    loss = mean_k |E_s(u_k)|_W~^2 / (its value at the start)  +  w_pose |log(gT^-1 g_hat_T)|_W~^2,
    W~ = W / lambda_max(W),

with Adam for a fixed number of steps. The derivatives ``xi_u^(k)`` come from Taylor-mode
propagation through the MLP (``_taylor_mlp``, exact); E_s from the trajectory module (each point's
jet as a local ``TwistPolynomial``); the end pose by the trajectory module's Magnus integrator
applied to the network (``_NetCurve`` has the ``twist`` interface it needs).

The plan returned is a degree-n ``TwistPolynomial`` fitted to the trained network (twist boundary
data exact by completion); the report measures that plan. ``success`` means the training loss
stayed finite and the plan's pose error is at most ``pose_tol``.
"""
from __future__ import annotations

import math
import time

import numpy.polynomial.polynomial as npoly
import torch
from torch import Tensor

from se3gym.geometry import se3
from se3gym.solvers import _common, _guess, _poly
from se3gym.solvers._taylor_mlp import TaylorMLP
from se3gym.problem import Limits
from se3gym.solvers.report import SolveReport, measure
from se3gym.trajectory import Boundary, TwistPolynomial, integrate

W_POSE = 1.0e3   # weight of the pose penalty (the EL term is normalised to 1 at the start)
FIT_POINTS = 200


class _NetCurve:
    """``xi_u(u) = base_u(u) + D(u) net(2u - 1)`` on normalised time [0, 1], ``D = (u (1-u))^(s-1)``.

    ``base_u(u) = T xi_base(T u)`` is the initial plan (it carries the twist boundary data; D and
    its first s-2 derivatives vanish at both ends, so the boundary data hold by construction).
    Has the ``twist(tau=...)`` interface of TwistPolynomial with ``T = 1``, so
    ``trajectory.integrate`` can integrate it."""

    def __init__(self, net: TaylorMLP, base: TwistPolynomial, s: int):
        self.net, self.base, self.s = net, base, s
        self.dtype, self.device = base.dtype, torch.device("cpu")
        self.T = torch.ones((), dtype=base.dtype)
        self.shape = torch.Size()
        self.d_coef = torch.as_tensor(npoly.polypow([0.0, 1.0, -1.0], s - 1), dtype=base.dtype)  # (u - u^2)^(s-1)

    def _d_jet(self, u: Tensor, order: int) -> Tensor:
        """(order + 1, M) derivatives of D at u."""
        n = self.d_coef.shape[0]
        rows = []
        for k in range(order + 1):
            c = torch.tensor([math.perm(j, k) for j in range(n)], dtype=u.dtype) * self.d_coef
            p = torch.stack([u ** max(j - k, 0) for j in range(n)], -1)
            rows.append(p @ torch.where(torch.arange(n) >= k, c, torch.zeros_like(c)))
        return torch.stack(rows)

    def jet(self, u: Tensor, order: int) -> Tensor:
        """(order + 1, M, 6) u-derivatives at u."""
        T = float(self.base.T)
        base = torch.stack([self.base.twist(T * u, order=k) * T ** (k + 1) for k in range(order + 1)])
        scale = 2.0 ** torch.arange(order + 1, dtype=u.dtype)
        N = self.net(2.0 * u - 1.0, order) * scale[:, None, None]  # input is 2u - 1
        D = self._d_jet(u, order)
        prod = [sum(math.comb(m, i) * D[i][:, None] * N[m - i] for i in range(m + 1)) for m in range(order + 1)]
        return base + torch.stack(prod)

    def twist(self, t: Tensor | None = None, order: int = 0, *, tau: Tensor | None = None) -> Tensor:
        return self.jet(tau if tau is not None else t, order)[order]


def _el(curve: _NetCurve, W: Tensor, s: int, u: Tensor) -> Tensor:
    """(M, 6) E_s in normalised time at u, from the network's jet (local polynomials at 0)."""
    jet = curve.jet(u, 2 * s - 1)  # (2s, M, 6)
    fact = torch.tensor([math.factorial(k) for k in range(2 * s)], dtype=u.dtype)
    coeffs = (jet / fact[:, None, None]).permute(1, 2, 0)  # (M, 6, 2s)
    return TwistPolynomial(coeffs, 1.0).el_residual(W, s, torch.zeros(1, dtype=u.dtype))[:, 0]


def _loss(curve: _NetCurve, b: Boundary, W: Tensor, Wn: Tensor, s: int, u: Tensor, n_steps: int,
          el_scale: float):
    E = _el(curve, W, s, u)
    l_el = ((E @ Wn) * E).sum(-1).mean() / el_scale
    g_hat = integrate.product(se3.exp(integrate.increments(curve, n_steps)))
    e = se3.log(se3.inverse(b.relative()) @ g_hat, check=False)
    l_pose = e @ Wn @ e
    return l_el + W_POSE * l_pose, (float(l_el.detach()), float(l_pose.detach()))


def bvp_nn(boundary: Boundary, W: Tensor, s: int = 3, T: float | Tensor | None = None, *,
           width: int = 64, depth: int = 3, steps: int = 1000, lr: float = 2e-3, seed: int = 0,
           n_points: int = 64, n_steps: int = 64, degree: int | None = None,
           pose_tol: float = 1e-2, initial: TwistPolynomial | None = None,
           limits: Limits | None = None) -> tuple[TwistPolynomial, SolveReport | list[SolveReport]]:
    """Train one physics-informed network per problem (see the module docstring).

    Args:
        boundary: :class:`Boundary` (batched or not); solved from I to ``g0^-1 gT``.
        W: (..., 6, 6) or (6, 6) SPD metric.
        s: order 1, 2 or 3.
        T: duration [s] (required).
        width, depth: MLP hidden width and number of hidden layers.
        steps: Adam steps (the fixed budget).
        lr: Adam learning rate (cosine-decayed to 1 % over the budget).
        seed: seed of the network initialisation (the global torch RNG is left as it was).
        n_points: collocation points of the EL residual (uniform in [0, 1]).
        n_steps: Magnus steps of the pose penalty and of the report.
        degree: degree of the returned polynomial (default 12 for s = 3, 10 otherwise).
        pose_tol: largest pose error of the returned plan counted a success.
        initial: unbatched plan the network corrects (default: ``_guess.decoupled_guess``, the
            same start as BVP-Opt).
        limits: only to measure the plan's ``dyn_violation`` (this baseline does not enforce limits).

    Returns:
        ``(plan, report)`` as :func:`se3gym.solvers.optimize`; ``report.iterations`` is the number
        of Adam steps and ``report.reason`` holds the final loss terms.
    """
    degree, _, batch = _common.check_args(boundary, W, s, T, limits, degree, n_steps, require_T=True)
    _common.check_start(initial, batch, "initial")
    for name, val in (("width", width), ("depth", depth), ("steps", steps), ("n_points", n_points)):
        if not isinstance(val, int) or isinstance(val, bool) or val < 1:
            raise ValueError(f"{name} must be an int >= 1, got {val!r}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr must be finite and > 0, got {lr}")
    plans, reports = [], []
    for _, b, Wi, Ti in _common.items(boundary, W, T, batch):
        t0 = time.perf_counter()
        dtype = torch.float64
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = TaylorMLP(width, depth, dtype)
        with torch.no_grad():  # start at the initial plan: zero correction
            net.layers[-1].weight.zero_()
            net.layers[-1].bias.zero_()
        base = initial.to(dtype) if initial is not None else _guess.decoupled_guess(b, Wi, Ti, s, degree)
        curve = _NetCurve(net, base, s)
        Wn = Wi / torch.linalg.eigvalsh(Wi)[-1]
        u = torch.linspace(0.0, 1.0, n_points, dtype=dtype)
        opt = torch.optim.Adam(net.parameters(), lr=lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=0.01 * lr)
        history = []
        terms = (math.nan,) * 2
        with torch.no_grad():
            E0 = _el(curve, Wi, s, u)
            el_scale = max(float(((E0 @ Wn) * E0).sum(-1).mean()), 1e-300)
        for _ in range(steps):
            opt.zero_grad()
            loss, terms = _loss(curve, b, Wi, Wn, s, u, n_steps, el_scale)
            if not torch.isfinite(loss):
                break
            loss.backward()
            opt.step()
            sched.step()
            history.append(float(loss.detach()))
        with torch.no_grad():
            tau = torch.linspace(0.0, 1.0, FIT_POINTS, dtype=dtype)
            plan = _poly.fit(tau, curve.twist(tau=tau) / Ti, b, Ti, s, degree)
        fig = measure(plan, b, Wi, s, limits, n_steps=n_steps)
        finite = len(history) == steps and all(math.isfinite(v) for v in fig.values())
        ok = finite and fig["pose_error"] <= pose_tol
        reason = (f"loss {history[-1] if history else math.nan:.4g} (EL {terms[0]:.3g}, pose {terms[1]:.3g}) "
                  f"after {len(history)} steps")
        if not finite:
            reason = "training diverged: " + reason
        elif not ok:
            reason += f"; pose error {fig['pose_error']:.3g} > {pose_tol:g}"
        fig.update(success=ok, reason=reason, iterations=len(history))
        plans.append(plan)
        reports.append(SolveReport(method="bvp_nn", time_s=time.perf_counter() - t0,
                                   loss_history=tuple(history), **fig))
    return _common.stack_plans(plans, batch, W.dtype), (reports if batch else reports[0])
