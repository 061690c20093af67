"""BVP-Opt: ``scipy.integrate.solve_bvp`` on the Euler–Lagrange equation (paper, Benchmark Comparison).

First-order system on [0, T] (duration fixed), state of size ``n = 12 s + 6``::

    y = [xi, xi', ..., xi^(2s-2),  R (9, row-major),  d (3)]
    xi^(k)'    = xi^(k+1)                      k = 0..2s-3
    xi^(2s-2)' = -F(xi, ..., xi^(2s-2))        from E_s = 0
    R' = R hat(omega),   d' = R v              (pose relative to g0)

``E_s = nabla^{2s-1} V + ...`` is affine in ``xi^(2s-1)`` with unit leading coefficient (the
curvature terms hold at most ``xi^(2s-3)``), so ``F`` is ``E_s`` evaluated with
``xi^(2s-1) = 0``. E_s at the mesh nodes comes from the trajectory module: each node's state is
the Taylor jet at t = 0 of a local degree-(2s-1) ``TwistPolynomial``, whose ``el_residual`` there
is exactly E_s of that jet. Boundary conditions (n of them): ``xi^(k)`` at both ends for
``k <= s-2``; ``R(0) = I``, ``d(0) = 0``; ``skew(R_T^T R(T)) = 0`` (3) and ``d(T) = d_T``.

Budget. ``solve_bvp`` has no iteration cap of its own (it refines the mesh until ``max_nodes``;
each mesh runs at most 8 Newton steps). Here "iterations" are Newton steps with a fresh
Jacobian, counted through the ``fun_jac`` we pass (one evaluation per step, on nodes and
midpoints); past ``max_iter`` the solve stops and is reported as a failure. The Jacobian's
Euler–Lagrange block is a forward difference (as SciPy's default), batched in one call; the
other blocks are exact.

The plan returned is a degree-n ``TwistPolynomial`` fitted (least squares, twist boundary data
exact by completion) to the solver's twist on a fine grid; the report measures that plan.
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch
from scipy.integrate import solve_bvp
from torch import Tensor

from se3gym.geometry.lie import hat, vee
from se3gym.solvers import _common, _guess, _poly
from se3gym.solvers._blas import blas_threads
from se3gym.problem import Limits
from se3gym.solvers.report import SolveReport, measure
from se3gym.trajectory import Boundary, TwistPolynomial

FIT_POINTS = 200  # samples of the solution the returned polynomial is fitted to
EL_CHUNK = 2048   # local polynomials per el_residual call
_EPS = torch.finfo(torch.float64).eps


class _Stop(Exception):
    """Ends a solve early: the Newton budget is spent or the iterate left the finite numbers."""


class _System:
    """The first-order EL system of one float64 problem (see the module docstring)."""

    def __init__(self, b: Boundary, W: Tensor, s: int, max_iter: int):
        self.b, self.W, self.s, self.K = b, W, s, 2 * s - 1
        self.n = 6 * self.K + 12
        self.g = b.relative()
        self.max_iter = max_iter
        self.jac_calls = 0
        self.dhat = hat(torch.eye(3, dtype=torch.float64))  # [j, c, b] = d hat(w)[c, b] / d w_j

    def split(self, y: Tensor):
        """(n, M) -> jet (M, K, 6), R (M, 3, 3), d (M, 3)."""
        M = y.shape[1]
        jet = y[: 6 * self.K].T.reshape(M, self.K, 6)
        R = y[6 * self.K: 6 * self.K + 9].T.reshape(M, 3, 3)
        return jet, R, y[6 * self.K + 9:].T

    def F(self, jet: Tensor) -> Tensor:
        """(M, K, 6) derivatives xi^(0..2s-2) -> (M, 6) E_s with xi^(2s-1) = 0."""
        if not bool(torch.isfinite(jet).all()):
            raise _Stop("solve_bvp diverged: the Newton iterate is not finite")
        fact = torch.tensor([math.factorial(k) for k in range(self.K)], dtype=torch.float64)
        coeffs = torch.cat((jet / fact[:, None], torch.zeros_like(jet[:, :1])), 1).transpose(1, 2)
        zero = torch.zeros(1, dtype=torch.float64)
        with torch.no_grad():  # in chunks of EL_CHUNK local polynomials
            E = [TwistPolynomial(c, 1.0).el_residual(self.W, self.s, zero) for c in coeffs.split(EL_CHUNK)]
        return torch.cat(E)[:, 0]

    def fun(self, x: np.ndarray, y_np: np.ndarray) -> np.ndarray:
        y = torch.from_numpy(np.ascontiguousarray(y_np))
        jet, R, _ = self.split(y)
        w, v = jet[:, 0, :3], jet[:, 0, 3:]
        d_jet = torch.cat((jet[:, 1:], -self.F(jet)[:, None]), 1)  # (M, K, 6)
        dR = R @ hat(w)
        dd = (R @ v[..., None])[..., 0]
        out = torch.cat((d_jet.reshape(-1, 6 * self.K), dR.reshape(-1, 9), dd), 1)
        return out.T.numpy()

    def fun_jac(self, x: np.ndarray, y_np: np.ndarray) -> np.ndarray:
        self.jac_calls += 1
        if self.jac_calls > 2 * self.max_iter:
            raise _Stop(f"iteration budget exhausted ({self.max_iter} Newton steps)")
        y = torch.from_numpy(np.ascontiguousarray(y_np))
        M, n, nj = y.shape[1], self.n, 6 * self.K
        jet, R, _ = self.split(y)
        J = torch.zeros(M, n, n, dtype=torch.float64)
        J[:, : nj - 6, 6:nj] = torch.eye(nj - 6, dtype=torch.float64)  # xi^(k)' = xi^(k+1)
        # EL block by a batched forward difference in the jet
        flat = jet.reshape(M, nj)
        h = math.sqrt(_EPS) * (1.0 + flat.abs())  # (M, nj)
        pert = flat[:, None, :] + torch.diag_embed(h)  # (M, nj, nj)
        F0 = self.F(jet)
        Fp = self.F(pert.reshape(M * nj, self.K, 6)).reshape(M, nj, 6)
        J[:, nj - 6: nj, :nj] = -((Fp - F0[:, None, :]) / h[..., None]).transpose(1, 2)
        # pose blocks: R' = R hat(w), d' = R v
        what = hat(jet[:, 0, :3])
        eye3 = torch.eye(3, dtype=torch.float64)
        J[:, nj:nj + 9, nj:nj + 9] = torch.einsum("ax,mcb->mabxc", eye3, what).reshape(M, 9, 9)
        J[:, nj:nj + 9, 0:3] = torch.einsum("mac,jcb->mabj", R, self.dhat).reshape(M, 9, 3)
        v = jet[:, 0, 3:]
        J[:, nj + 9:, nj:nj + 9] = torch.einsum("ax,mc->maxc", eye3, v).reshape(M, 3, 9)
        J[:, nj + 9:, 3:6] = R
        return J.permute(1, 2, 0).numpy()

    def bc(self, ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
        a, b_ = torch.from_numpy(ya)[:, None], torch.from_numpy(yb)[:, None]
        jet_a, R_a, d_a = self.split(a)
        jet_b, R_b, d_b = self.split(b_)
        res = []
        for k in range(self.s - 1):
            res += [jet_a[0, k] - self.b.derivative(k, "start"), jet_b[0, k] - self.b.derivative(k, "end")]
        R_T, d_T = self.g[:3, :3], self.g[:3, 3]
        E = R_T.T @ R_b[0]
        res += [(R_a[0] - torch.eye(3, dtype=torch.float64)).reshape(9), d_a[0],
                vee(0.5 * (E - E.T)), d_b[0] - d_T]
        return torch.cat(res).numpy()

    def initial(self, plan: TwistPolynomial, m: int) -> tuple[np.ndarray, np.ndarray]:
        """Mesh of m nodes and the state of ``plan`` on it."""
        T = float(plan.T)
        t = torch.linspace(0.0, T, m, dtype=torch.float64)
        jet = torch.stack([plan.twist(t, order=k) for k in range(self.K)], 1)  # (m, K, 6)
        G = plan.poses(m - 1)
        y = torch.cat((jet.reshape(m, -1), G[:, :3, :3].reshape(m, 9), G[:, :3, 3]), 1)
        return t.numpy(), y.T.numpy()


def _plan_of(sol, start: TwistPolynomial, b: Boundary, T: float, s: int, degree: int) -> tuple[TwistPolynomial, str]:
    """The degree-n plan fitted to ``solve_bvp``'s solution, and why it could not be ("" if it could).

    Without a solution object, or where the solution's twist is not finite on the fit grid (a
    diverged Newton iterate can leave NaN or Inf in it), the initial plan is returned so a finite
    plan always comes back; the caller reports the failure."""
    if sol is None:
        return start, ""
    t = torch.linspace(0.0, T, FIT_POINTS, dtype=torch.float64)
    xi = torch.from_numpy(np.asarray(sol(t.numpy()), dtype=np.float64)[:6].T.copy())
    if not bool(torch.isfinite(xi).all()):
        return start, "solve_bvp's solution is not finite (diverged); the initial plan is returned"
    return _poly.fit(t / T, xi, b, T, s, degree), ""


def bvp_opt(boundary: Boundary, W: Tensor, s: int = 3, T: float | Tensor | None = None, *,
            degree: int | None = None, max_nodes: int = 5000, max_iter: int = 100, tol: float = 1e-6,
            n_mesh: int = 65, n_steps: int = 128, pose_tol: float = 1e-6,
            initial: TwistPolynomial | None = None, limits: Limits | None = None,
            ) -> tuple[TwistPolynomial, SolveReport | list[SolveReport]]:
    """Solve the Euler–Lagrange boundary-value problem with SciPy's collocation solver.

    Args:
        boundary: :class:`Boundary` (batched or not); solved from I to ``g0^-1 gT``.
        W: (..., 6, 6) or (6, 6) SPD metric.
        s: order 1, 2 or 3.
        T: duration [s] (required: the baseline does not optimise it).
        degree: degree of the returned polynomial (default 12 for s = 3, 10 otherwise).
        max_nodes: ``solve_bvp``'s mesh-size limit.
        max_iter: Newton steps (Jacobian evaluations) allowed in all (module docstring).
        tol: ``solve_bvp``'s relative residual tolerance (``bc_tol`` too).
        n_mesh: nodes of the initial uniform mesh.
        n_steps: Magnus steps used to measure the returned plan's end pose.
        pose_tol: largest pose error ``||log(gT^-1 g_hat)||_W^2`` of the returned plan counted a
            success.
        initial: unbatched plan for the initial mesh (default: ``_guess.decoupled_guess``).
        limits: only to measure the plan's ``dyn_violation`` (this baseline does not enforce limits).

    Returns:
        ``(plan, report)`` as :func:`se3gym.solvers.optimize` (a list of reports for a batch);
        a failed solve reports ``success=False`` with solve_bvp's message (or the budget).
    """
    degree, _, batch = _common.check_args(boundary, W, s, T, limits, degree, n_steps, require_T=True)
    _common.check_start(initial, batch, "initial")
    for name, val, lo in (("max_nodes", max_nodes, 3), ("max_iter", max_iter, 1), ("n_mesh", n_mesh, 3)):
        if not isinstance(val, int) or val < lo:
            raise ValueError(f"{name} must be an int >= {lo}, got {val!r}")
    if not (tol > 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be finite and > 0, got {tol}")
    plans, reports = [], []
    for _, b, Wi, Ti in _common.items(boundary, W, T, batch):
        t0 = time.perf_counter()
        sys_ = _System(b, Wi, s, max_iter)
        start = initial.to(torch.float64) if initial is not None else _guess.decoupled_guess(b, Wi, Ti, s, degree)
        x0, y0 = sys_.initial(start, n_mesh)
        reason, ok, sol = "", False, None
        with blas_threads(1):
            try:
                res = solve_bvp(sys_.fun, sys_.bc, x0, y0, fun_jac=sys_.fun_jac, tol=tol, bc_tol=tol,
                                max_nodes=max_nodes)
                ok, reason, sol = bool(res.success), f"solve_bvp: {res.message}", res.sol
            except _Stop as stop:
                reason = str(stop)
        plan, why = _plan_of(sol, start, b, Ti, s, degree)
        if why:
            ok, reason = False, f"{reason}; {why}" if reason else why
        fig = measure(plan, b, Wi, s, limits, n_steps=n_steps)
        if ok and not fig["pose_error"] <= pose_tol:
            ok, reason = False, f"{reason}; fitted plan pose error {fig['pose_error']:.3g} > {pose_tol:g}"
        fig.update(success=ok, reason=reason, iterations=sys_.jac_calls // 2)
        plans.append(plan)
        reports.append(SolveReport(method="bvp_opt", time_s=time.perf_counter() - t0, **fig))
    return _common.stack_plans(plans, batch, W.dtype), (reports if batch else reports[0])
