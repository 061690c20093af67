"""Reference optimum of the paper's constrained problem (Learning Structured SE(3) Trajectories).

Over the free coefficients ``c_f`` (twist polynomial of degree n, completed so the twist boundary
data hold by construction) and, unless given, the duration ``T``::

    min   J_s(c_f, T) + alpha_t T                 (alpha_t T only when T is free)
    s.t.  vee log(gT^-1 g_hat_T) = 0              (6 equations; g_hat_T by 4th-order Magnus)
          |omega^(i)(t_k)| <= lambda_d,i omega^(i)_max,  |v^(i)(t_k)| <= lambda_d,i v^(i)_max
                                                  (i = 0..s-2, t_k = k T/M, k = 1..M-1)
          T_EPS <= T <= T_max

solved with SciPy's SLSQP; gradients and Jacobians are exact (torch autograd, float64).

Variables. ``x = [z, log T]`` with ``c_f = z P^T / T`` (``P``: the orthonormal free basis of
:mod:`se3gym.solvers._poly`). ``z`` holds twist-per-unit-normalised-time coefficients, so for
rest-to-rest data the path does not move when only T does, and the flat part of the energy is
``T^(1-2s) sum_j z_j^T W z_j``. SLSQP runs on ``x = x0 + M w`` with ``M`` the inverse square
root of that flat Hessian (and of the curvature in log T), so its identity start is well scaled.
The rate constraints are linear in ``z`` at fixed T; their Jacobian is assembled from the basis.

Initial guess: ``_guess.decoupled_guess`` (rotation from the flat guess, translation of the metric's
centre as the world-frame Euclidean optimum) at the best of a log-spaced set of durations (lowest
objective among those within the limits), then Gauss–Newton steps on the pose equation;
after SLSQP, minimum-norm Gauss–Newton steps polish the pose equation to rounding.
"""
from __future__ import annotations

import math
import time
import warnings

import numpy as np
import torch
import torch.autograd.forward_ad as fwAD
from scipy.optimize import minimize
from torch import Tensor

from se3gym.geometry import se3
from se3gym.solvers import _common, _guess, _poly
from se3gym.solvers._blas import blas_threads
from se3gym.problem import Limits
from se3gym.solvers.report import SolveReport, measure
from se3gym.trajectory import T_EPS, T_MAX, Boundary, TwistPolynomial, complete_coefficients

DEFAULT_ALPHA_T = 50.0  # the paper's example weight of the time term [energy units / s]
N_T_CANDIDATES = 10     # durations tried for the initial guess (log-spaced, then a parabola step)


class _Problem:
    """One unbatched float64 problem; see the module docstring for the variables."""

    def __init__(self, b: Boundary, W: Tensor, s: int, degree: int, T_fixed, limits, alpha_t, n_steps, n_points):
        self.b, self.W, self.s, self.degree = b, W, s, degree
        self.T_fixed, self.limits, self.alpha_t, self.n_steps = T_fixed, limits, alpha_t, n_steps
        self.T_max = limits.T_max if limits is not None else T_MAX
        self.g_inv = se3.inverse(b.relative())
        self.B, self.P = _poly.basis(degree, s, torch.float64)
        self.nf = self.B.shape[1]
        self.nz = 6 * self.nf
        self.orders = list(range(min(s - 1, 2))) if limits is not None else []
        # the paper's grid t_k = k T / M, k = 1..M-1 (t_M = T carries the boundary data, fixed)
        self.n_points = n_points
        self.tau = torch.arange(1, n_points, dtype=torch.float64) / n_points
        self.psi = [_poly._psi_values(self.P, self.B, self.tau, i).T for i in self.orders]  # (M, n_f)
        self.zero_free = torch.zeros(6, self.nf, dtype=torch.float64)
        self._values: dict = {}
        self._derivs: dict = {}

    # ---------------------------------------------------------------- the functions of x
    def split(self, x: Tensor) -> tuple[Tensor, Tensor]:
        z = x[: self.nz].reshape(6, self.nf)
        if self.T_fixed is not None:
            return z, torch.tensor(self.T_fixed, dtype=torch.float64)
        # exp(log T_max) can round above T_max (10.000000000000002): the clamp keeps T in bounds
        T = torch.exp(x[self.nz]).clamp(T_EPS, self.T_max)
        return z, T

    def plan(self, x: Tensor) -> TwistPolynomial:
        z, T = self.split(x)
        return _poly.plan_from_z(z / T, self.b, T, self.s, self.P)

    def objective(self, x: Tensor) -> Tensor:
        p = self.plan(x)
        J = p.energy(self.W, self.s)
        return J + self.alpha_t * p.T if self.T_fixed is None else J

    def pose_residual(self, x: Tensor) -> Tensor:
        return se3.log(self.g_inv @ self.plan(x).end_pose(self.n_steps), check=False)

    def rates(self, x: Tensor) -> Tensor:
        """(len(orders), M, 6) twist derivatives at the collocation points."""
        p = self.plan(x)
        return torch.stack([p.twist(tau=self.tau, order=i) for i in self.orders])

    def x_of(self, z: Tensor, T: float) -> Tensor:
        """Variables from raw free coordinates ``z`` (c_f = z P^T) at duration T."""
        zu = (z * T).flatten()
        return zu if self.T_fixed is not None else torch.cat((zu, torch.tensor([math.log(T)], dtype=torch.float64)))

    # ---------------------------------------------------------------- SLSQP interface
    def set_start(self, x0: Tensor) -> None:
        """``x = x0 + M w``: ``M`` the inverse square root of the flat Hessian (module docstring)."""
        with torch.no_grad():
            F0 = float(self.objective(x0))
            _, T = self.split(x0)
            J0 = float(self.plan(x0).energy(self.W, self.s))
        self.scale = 1.0 / max(abs(F0), 1e-300)
        lam, V = torch.linalg.eigh(self.W)
        W_isqrt = (V / lam.sqrt()) @ V.T
        h_z = 2.0 * float(T) ** (1 - 2 * self.s) * self.scale
        M = torch.zeros(x0.shape[0], x0.shape[0], dtype=torch.float64)
        M[: self.nz, : self.nz] = torch.kron(W_isqrt, torch.eye(self.nf, dtype=torch.float64)) / math.sqrt(h_z)
        if self.T_fixed is None:  # F(log T) ~ J0 T^(1-2s) + alpha T near x0
            h_t = ((2 * self.s - 1) ** 2 * J0 + self.alpha_t * float(T)) * self.scale
            M[self.nz, self.nz] = 1.0 / math.sqrt(max(h_t, 1e-12))
        self.x0, self.M = x0, M

    def to_x(self, w) -> Tensor:
        return self.x0 + self.M @ torch.as_tensor(w, dtype=torch.float64)

    def values(self, w_np: np.ndarray) -> dict:
        """Objective (scaled) and constraint values at ``w`` (cached; no derivatives)."""
        key = w_np.tobytes()
        if key in self._values:
            return self._values[key]
        with torch.no_grad():
            x = self.to_x(w_np)
            out = {"f": float(self.objective(x)) * self.scale, "eq": self.pose_residual(x).numpy()}
            if self.orders:
                q = self.rates(x)
                out["ineq"] = torch.cat([1.0 - (q[n, :, p] ** 2).sum(-1) / bound ** 2
                                         for n, i in enumerate(self.orders)
                                         for p, bound in zip((slice(0, 3), slice(3, 6)), self.limits.bounds(i))]).numpy()
        self._values = {key: out}
        return out

    def derivatives(self, w_np: np.ndarray) -> dict:
        """Gradient and constraint Jacobians in ``w`` at ``w`` (cached)."""
        key = w_np.tobytes()
        if key in self._derivs:
            return self._derivs[key]
        x = self.to_x(w_np).requires_grad_(True)
        (grad,) = torch.autograd.grad(self.objective(x), x)
        e = self.pose_residual(x)
        out = {"grad": (self.M.T @ grad).numpy() * self.scale, "eq": (_common.jacobian(e, x) @ self.M).numpy()}
        if self.orders:
            out["ineq"] = (self._rate_jacobian(x.detach()) @ self.M).numpy()
        self._derivs = {key: out}
        return out

    def _rate_jacobian(self, x: Tensor) -> Tensor:
        """Jacobian in x of the rate constraints ``1 - |part|^2 / bound^2`` (order, part, point).

        ``q_i = A_i(T) + Z_i``, ``Z_i = T^(-i-1) Psi_i z^T`` (linear in z), A_i from the completed
        boundary part; ``d q / d log T`` by forward mode through the completion."""
        z, T = self.split(x)
        q = self.rates(x)  # (I, M, 6)
        psi = torch.stack(self.psi)  # (I, M, n_f)
        tpow = torch.stack([T ** (-i - 1) for i in self.orders])  # (I,)
        coef = torch.tensor([[-2.0 / bw ** 2] * 3 + [-2.0 / bv ** 2] * 3
                             for bw, bv in (self.limits.bounds(i) for i in self.orders)], dtype=torch.float64)
        dq = q * coef[:, None, :]  # (I, M, 6): d c / d q per component
        mask = torch.tensor([[1.0] * 3 + [0.0] * 3, [0.0] * 3 + [1.0] * 3], dtype=torch.float64)  # (part, c)
        Jz = torch.einsum("ikc,ikj,i,pc->ipkcj", dq, psi, tpow, mask)  # rows (i, part, k), cols (c, j)
        n_i, _, M = Jz.shape[:3]
        Jz = Jz.reshape(n_i * 2 * M, self.nz)
        if self.T_fixed is not None:
            return Jz
        # d a_part / dT by forward mode (one direction); torch's first forward-mode call registers
        # its decompositions through the deprecated torch.jit.script: silence that FutureWarning
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*torch.jit.script.*", category=FutureWarning)
            with fwAD.dual_level():
                dual = complete_coefficients(self.zero_free, self.b, fwAD.make_dual(T, torch.ones_like(T)), self.s)
                da = fwAD.unpack_dual(dual).tangent
        da = torch.zeros(6, self.B.shape[0], dtype=torch.float64) if da is None else da.clone()
        dpart = TwistPolynomial.from_normalized(da, T)
        Z = torch.einsum("ikj,cj,i->ikc", psi, z, tpow)  # (I, M, 6)
        A = q - Z
        order = torch.tensor(self.orders, dtype=torch.float64)[:, None, None]
        dA = torch.stack([dpart.twist(tau=self.tau, order=i) for i in self.orders]) - order / T * A
        dq_dlogT = T * dA - (order + 1) * Z
        JT = torch.einsum("ikc,ikc,pc->ipk", dq, dq_dlogT, mask).reshape(-1, 1)
        return torch.cat((Jz, JT), 1)

    # ---------------------------------------------------------------- helpers
    def max_rate(self, x: Tensor) -> float:
        """Largest normalized rate at the collocation points (<= 1 inside the limits)."""
        if not self.orders:
            return 0.0
        with torch.no_grad():
            q = self.rates(x)
        return max(float(self.limits.normalized_rates(q[n], i).max()) for n, i in enumerate(self.orders))

    def project_pose(self, x: Tensor, iters: int) -> Tensor:
        """Minimum-norm Gauss–Newton steps in z on the pose equation (T fixed)."""
        best = x.detach()
        with torch.no_grad():
            best_r = float(self.pose_residual(best).norm())
        for _ in range(iters):
            if best_r < 1e-14:
                break
            xg = best.clone().requires_grad_(True)
            r = self.pose_residual(xg)
            J = _common.jacobian(r, xg)[:, : self.nz].detach()
            step = torch.linalg.lstsq(J, r.detach()[:, None]).solution[:, 0]
            cand = best.clone()
            cand[: self.nz] -= step
            with torch.no_grad():
                cand_r = float(self.pose_residual(cand).norm())
            if not math.isfinite(cand_r) or cand_r >= best_r:
                break
            best, best_r = cand, cand_r
        return best


def _initial_x(pr: _Problem, warm_start: TwistPolynomial | None, T_max: float) -> Tensor:
    if warm_start is not None:
        T = float(warm_start.T) if pr.T_fixed is None else pr.T_fixed
        if not T_EPS <= T <= T_max:
            raise ValueError(f"warm start duration {T} s is outside [{T_EPS}, {T_max}] s")
        if pr.T_fixed is not None and abs(float(warm_start.T) - T) > 1e-12 * T:
            raise ValueError(f"warm start duration {float(warm_start.T)} s differs from the fixed T = {T} s")
        return pr.x_of(_poly.z_from_plan(warm_start.to(torch.float64), pr.s, pr.degree), T)
    if pr.T_fixed is not None:
        return pr.project_pose(pr.x_of(_guess.guess_z(pr.b, pr.W, pr.T_fixed, pr.s, pr.degree), pr.T_fixed), 8)

    def score(T: float):  # (excess rate, objective) of the guess at duration T
        x = pr.x_of(_guess.guess_z(pr.b, pr.W, T, pr.s, pr.degree), T)
        with torch.no_grad():
            return (max(pr.max_rate(x) - 1.0, 0.0), float(pr.objective(x))), x

    logs = np.linspace(math.log(max(0.05, T_EPS)), math.log(T_max), N_T_CANDIDATES)
    scored = [score(math.exp(t)) for t in logs]
    k = min(range(len(scored)), key=lambda i: scored[i][0])
    best = scored[k]
    if 0 < k < len(scored) - 1 and all(scored[i][0][0] == 0.0 for i in (k - 1, k, k + 1)):
        f0, f1, f2 = (scored[i][0][1] for i in (k - 1, k, k + 1))
        curv = f0 - 2 * f1 + f2
        if curv > 0:  # vertex of the parabola through the three objective values in log T
            t = logs[k] + 0.5 * (logs[1] - logs[0]) * (f0 - f2) / curv
            cand = score(math.exp(min(max(t, logs[k - 1]), logs[k + 1])))
            best = min(best, cand, key=lambda c: c[0])
    return pr.project_pose(best[1], 8)


def _solve_one(pr: _Problem, warm_start, T_max, tol, max_iter, pose_tol) -> tuple[TwistPolynomial, dict]:
    x0 = _initial_x(pr, warm_start, T_max)
    pr.set_start(x0)
    cons = [{"type": "eq", "fun": lambda w: pr.values(w)["eq"], "jac": lambda w: pr.derivatives(w)["eq"]}]
    if pr.orders:
        cons.append({"type": "ineq", "fun": lambda w: pr.values(w)["ineq"], "jac": lambda w: pr.derivatives(w)["ineq"]})
    bounds = [(None, None)] * pr.nz
    if pr.T_fixed is None:
        t0, st = float(x0[pr.nz]), float(pr.M[pr.nz, pr.nz])
        bounds.append(((math.log(T_EPS) - t0) / st, (math.log(T_max) - t0) / st))
    res = minimize(lambda w: pr.values(w)["f"], np.zeros(x0.shape[0]), jac=lambda w: pr.derivatives(w)["grad"],
                   method="SLSQP", bounds=bounds, constraints=cons, options={"maxiter": max_iter, "ftol": tol})
    x = pr.project_pose(pr.to_x(res.x), 4)
    with torch.no_grad():
        plan = pr.plan(x)
    rate = pr.max_rate(x)
    figures = measure(plan, pr.b, pr.W, pr.s, pr.limits, n_steps=pr.n_steps, n_points=pr.n_points)
    reasons = []
    if res.status != 0:
        reasons.append(f"SLSQP: {res.message}")
    if not figures["pose_error"] <= pose_tol:
        reasons.append(f"pose error {figures['pose_error']:.3g} > {pose_tol:g}")
    if rate > 1.0 + 1e-6:
        reasons.append(f"dynamic limits exceeded at collocation points ({rate:.4g} x bound)")
    success = not reasons
    figures.update(success=success, reason="converged" if success else "; ".join(reasons), iterations=int(res.nit))
    return plan, figures


def optimize(boundary: Boundary, W: Tensor, s: int = 3, T: float | Tensor | None = None,
             limits: Limits | None = None, *, degree: int | None = None,
             alpha_t: float = DEFAULT_ALPHA_T, warm_start: TwistPolynomial | None = None,
             tol: float = 1e-8, max_iter: int = 1000, n_steps: int = 128, n_points: int = 50,
             pose_tol: float = 1e-8) -> tuple[TwistPolynomial, SolveReport | list[SolveReport]]:
    """Solve the constrained minimum-energy(-and-time) problem for each boundary problem.

    Args:
        boundary: :class:`Boundary` (batched or not); the problem is solved from ``I`` to
            ``g0^-1 gT`` (left invariance), so the plan starts at the identity.
        W: (..., 6, 6) or (6, 6) SPD metric, broadcast against the boundary batch.
        s: order 1 (geodesic), 2 or 3 (minimum jerk, default).
        T: fixed duration [s] (a number or a batch tensor), or None to optimise ``T`` in
            ``[T_EPS, T_max]`` with the time term ``alpha_t T``.
        limits: dynamic limits (also gives ``T_max``); None: no rate limits, ``T_max = 10 s``.
        degree: polynomial degree (default 12 for s = 3, 10 otherwise).
        alpha_t: weight of the time term [energy units / s] (free T only).
        warm_start: unbatched plan to start from (its free coefficients, and its T if T is free).
        tol: SLSQP ``ftol`` on the objective divided by its initial value.
        max_iter: SLSQP iteration limit.
        n_steps: Magnus steps of the end pose (the discretization the pose equation holds on).
        n_points: M of the collocation grid ``t_k = k T / M`` of the rate limits (and of the
            report's EL residual and violation).
        pose_tol: largest terminal pose error ``||log(gT^-1 g_hat)||_W^2`` counted a success.

    Returns:
        ``(plan, report)``: a ``TwistPolynomial`` with the boundary's batch shape in the dtype of
        ``W``, and a :class:`SolveReport` (a list of them, row-major, for a batch). A batch is
        solved one problem at a time; the computation runs in float64 whatever the input dtype.
        A failed solve still returns its last plan, with ``success=False`` and the reason.

    Raises:
        ValueError: bad shapes or dtypes, T <= 0 or T > T_max, a degree out of range, boundary
            twist data outside the limits.
    """
    degree, T_max, batch = _common.check_args(boundary, W, s, T, limits, degree, n_steps)
    if not (math.isfinite(alpha_t) and alpha_t >= 0):
        raise ValueError(f"alpha_t must be finite and >= 0, got {alpha_t}")
    if T is None and alpha_t == 0:
        raise ValueError("with T free, alpha_t must be > 0 (else longer is always cheaper)")
    _common.check_start(warm_start, batch, "warm_start")
    if not isinstance(n_points, int) or n_points < 2:
        raise ValueError(f"n_points must be an int >= 2, got {n_points!r}")
    plans, reports = [], []
    for _, b, Wi, Ti in _common.items(boundary, W, T, batch):
        t0 = time.perf_counter()
        pr = _Problem(b, Wi, s, degree, Ti, limits, alpha_t, n_steps, n_points)
        with blas_threads(1):
            plan, fig = _solve_one(pr, warm_start, T_max, tol, max_iter, pose_tol)
        plans.append(plan)
        reports.append(SolveReport(method="optimize", time_s=time.perf_counter() - t0, **fig))
    return _common.stack_plans(plans, batch, W.dtype), (reports if batch else reports[0])
