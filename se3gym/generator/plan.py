"""Inference with a trained generator: batched planning, refinement, the distribution check.

``plan(gen, boundary, W, refine=False, return_info=False)`` is what :meth:`Generator.plan` calls:

1. checks the inputs (``ValueError`` naming what is wrong) and flags problems outside the training
   distribution (:func:`distribution_flags`), with an :class:`OutOfDistributionWarning`;
2. runs the network without gradients (its weights in their dtype, the plan in the problem's);
3. with ``refine=True`` (or ``"pose"``), runs :func:`se3gym.generator.refine.gauss_newton` in
   float64 on the head output so the terminal pose error ``|log(gT^-1 g_hat_T)|_W^2`` (Magnus-4,
   ``cfg.n_steps`` steps) drops to ``tol``; the boundary twist data stay exact (completion). With
   ``refine="energy"`` :func:`se3gym.generator.polish.polish_energy` first lowers the energy
   ``J_s`` at the network's duration with the pose held (``polish_iterations`` constrained
   Gauss-Newton steps), then the pose is refined as before; ``refine="optimal"`` also moves the
   duration, minimising ``J_s + alpha_t T`` (the reference optimizer's objective), and
   ``refine="fast"`` is that polish on a budget of :data:`FAST_POLISH_ITERATIONS` steps per phase
   (on the methods benchmark within 1.02x of the optimum in the median of every family, worst
   1.74x, at a fifth of the converged polish's cost); all three keep the
   generator's dynamic limits (``cfg.limits``) through a penalty on their excess
   (:class:`se3gym.generator.polish.DynPenalty`, the optimizer's 100-point grid), in a second polish
   phase that starts from the unconstrained one's result;
4. returns the :class:`~se3gym.trajectory.TwistPolynomial` (plans start at I: left invariance),
   and with ``return_info=True`` also a :class:`PlanInfo`.

``propose(gen, boundary, W, refine=False)`` (:meth:`Generator.propose`) stops one step earlier: it
returns the network's free coefficients ``c`` and raw duration ``tau`` as a :class:`Proposal`, the
handle for residual policies and for warm-starting solvers; ``Proposal.plan(dc, dtau)`` adds
residuals and completes, and with none it is exactly the plan :func:`plan` returns.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from functools import lru_cache

import torch
from torch import Tensor

from se3gym._checks import broadcast_shapes
from se3gym.generator import _feature_kernels
from se3gym.generator.features import _flag_tables, distribution_flags, features  # noqa: F401  (re-exported)
from se3gym.geometry import metrics, se3
from se3gym.geometry.metrics import check_metric
from se3gym.generator.refine import gauss_newton
from se3gym.problem import BOUNDARY_SLACK
from se3gym.generator.prior import homogeneous, inverse_softplus
from se3gym.trajectory import T_EPS, Boundary, TwistPolynomial, _kernels, pose_error
from se3gym.trajectory.completion import _duration

POLISH_ITERATIONS = 60  # most constrained Gauss-Newton steps of refine="energy" | "optimal"
FAST_POLISH_ITERATIONS = 12  # the same for refine="fast" (the "optimal" polish on a fixed budget)
POLISH_RTOL = 1e-4  # a problem's polish stops when a Gauss-Newton step gains less (relative merit)
DEFAULT_ALPHA_T = 50.0  # time weight of refine="optimal" (the reference optimizer's default)



class OutOfDistributionWarning(UserWarning):
    """Boundary data or a metric outside what the generator was trained on."""


class RefinementWarning(UserWarning):
    """The terminal-pose refinement stopped at its iteration limit above its tolerance for some
    problems (their plans end off the goal by ``PlanInfo.pose_error``)."""


@dataclass
class PlanInfo:
    """What :func:`plan` did, per problem (batch shape ``...``).

    Attributes:
        raw_pose_error: (...) ``|log(gT^-1 g_hat_T)|_W^2`` of the network's plan.
        pose_error: (...) the same after refinement (measured in float64 on the refined coefficients,
            before they return to the problem's dtype); equal to ``raw_pose_error`` without it.
        iterations: (...) int64 Gauss-Newton iterations used (0 without refinement).
        converged: (...) bool, ``pose_error <= tol``.
        ood: (...) bool, any distribution flag set.
        flags: name -> (...) bool mask, see :func:`distribution_flags`.
        T_at_max: (...) bool, the duration hit ``T_max``.
        finite: (...) bool, every coefficient finite.
        refined: whether refinement ran.
        polished: whether the energy polish ran (``refine="energy"``).
        time_ms: wall-clock time of the whole call [ms].
    """

    raw_pose_error: Tensor
    pose_error: Tensor
    iterations: Tensor
    converged: Tensor
    ood: Tensor
    flags: dict = field(default_factory=dict)
    T_at_max: Tensor | None = None
    finite: Tensor | None = None
    refined: bool = False
    polished: bool = False
    time_ms: float = 0.0

    @property
    def max_iterations(self) -> int:
        """Iterations of the slowest problem."""
        return int(self.iterations.max()) if self.iterations.numel() else 0


def _check(boundary: Boundary, W: Tensor, delta: float | None = None) -> tuple[torch.Size, tuple | None]:
    """The broadcast batch of a planning call's inputs, after checking them; with ``delta`` also the
    metric embedding and condition numbers where the compiled pass serves (``(z, cond)``, batch of
    ``W``; else None)."""
    if not isinstance(boundary, Boundary):
        raise ValueError(f"boundary must be a se3gym.trajectory.Boundary, got {type(boundary).__name__}")
    summary = None if delta is None else _feature_kernels.metric_summary(W, delta)
    if summary is None:
        check_metric(W)
    if W.dtype != boundary.dtype:
        raise ValueError(f"W has dtype {W.dtype} but the boundary has {boundary.dtype}")
    try:
        return broadcast_shapes(boundary.shape, W.shape[:-2]), summary
    except RuntimeError:
        raise ValueError(f"boundary batch {tuple(boundary.shape)} and W {tuple(W.shape)} do not broadcast") from None


@torch.no_grad()
def plan(gen, boundary: Boundary, W: Tensor, refine: bool | str = False, return_info: bool = False, *,
         tol: float = 1e-10, max_iter: int = 20, warn: bool = True, jacobian: str = "linearized",
         polish_iterations: int | None = None, alpha_t: float = DEFAULT_ALPHA_T):
    """Plan trajectories for a batch of problems (see the module docstring).

    Args:
        gen: a :class:`~se3gym.generator.Generator`.
        boundary: :class:`Boundary` with batch shape ``...`` (float32 or float64).
        W: (..., 6, 6) or (6, 6) SPD metric, same dtype.
        refine: ``False``; ``True`` or ``"pose"``: Gauss-Newton refinement of the terminal pose;
            ``"energy"``: the energy polish at fixed T, then the pose refinement; ``"optimal"``: the
            polish of ``J_s + alpha_t T`` over the coefficients and T, then the pose refinement;
            ``"fast"``: ``"optimal"`` with :data:`FAST_POLISH_ITERATIONS` polish steps per phase.
        return_info: also return a :class:`PlanInfo`.
        tol: refinement target for ``|log(gT^-1 g_hat_T)|_W^2``.
        max_iter: refinement iteration limit.
        warn: emit an :class:`OutOfDistributionWarning` when a problem is flagged, and one
            :class:`RefinementWarning` per call when a refined plan did not reach ``tol``.
        jacobian: refinement Jacobian, ``"linearized"`` (fast) or ``"autograd"`` (exact, slow).
        polish_iterations: constrained Gauss-Newton steps of ``refine="energy"|"optimal"``, in
            each of its two phases (without, then with the limit penalty; default
            :data:`POLISH_ITERATIONS`; :data:`FAST_POLISH_ITERATIONS` for ``"fast"``).
        alpha_t: time weight of ``refine="optimal"`` [energy units / s] (the reference optimizer's).

    Returns:
        ``TwistPolynomial`` (batch ``...``, the problem's dtype, from I), or ``(poly, PlanInfo)``.
    """
    t0 = time.perf_counter()
    prop = _propose(gen, boundary, W, refine, tol, max_iter, warn, jacobian, measure=return_info,
                    polish_iterations=polish_iterations, alpha_t=alpha_t)
    poly = prop.plan()
    if not return_info:
        return poly
    info = prop.info
    info.T_at_max = poly.T >= gen.cfg.limits.T_max
    info.finite = torch.isfinite(poly.normalized).all(-1).all(-1)
    info.time_ms = 1e3 * (time.perf_counter() - t0)
    return poly, info


def warm_up(gen) -> float:
    """Compile the compiled kernels (or load them from numba's disk cache) with one small refined
    plan of ``gen`` and its poses, so that a timed run does not pay it: ~15 s the first time after an
    install, ~0.1-0.3 s later. Returns the seconds taken (0 where the kernels are off)."""
    if not _kernels.enabled():
        return 0.0
    t0 = time.perf_counter()
    dtype = gen.net.input_shift.dtype
    eye = torch.eye(4, dtype=dtype)[None]
    goal = se3.exp(torch.tensor([[0.1, 0.0, 0.0, 0.5, 0.0, 0.0]], dtype=dtype))
    gen.plan(Boundary.rest(eye, goal), torch.eye(6, dtype=dtype)[None], refine=True, warn=False).poses(gen.cfg.n_steps)
    return time.perf_counter() - t0


def kernels_cached() -> bool | None:
    """Whether the planning kernels :func:`warm_up` compiles are in numba's disk cache already (so
    the warm-up is quick); None where that cannot be told."""
    from se3gym.generator import _feature_kernels, _refine_kernel

    return _kernels.disk_cached(_kernels, _refine_kernel, _feature_kernels)


def _warn_ood(flags: dict, batch: torch.Size, device, warn: bool) -> Tensor:
    """The union of the distribution flags; an :class:`OutOfDistributionWarning` if any is set."""
    ood = torch.stack(list(flags.values())).any(0) if flags else torch.zeros(batch, dtype=torch.bool, device=device)
    if warn and bool(ood.any()):
        names = [k for k, m in flags.items() if bool(m.any())]
        warnings.warn(f"{int(ood.sum())} of {ood.numel()} problems lie outside the generator's training "
                      f"distribution ({', '.join(names)}); the plans may be poor (see PlanInfo.flags)",
                      OutOfDistributionWarning, stacklevel=4)
    return ood


def _flatten(bd: Boundary, W: Tensor, batch: torch.Size) -> tuple[Boundary, Tensor]:
    """Boundary and W broadcast to ``batch`` and flattened to one dim (B,)."""
    B = batch.numel()
    if len(batch) == 1 and W.shape[:-2] == batch and all(
            getattr(bd, k).shape[:1] == batch and getattr(bd, k).dim() == (3 if k in ("g0", "gT") else 2)
            for k in ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT")):
        return bd, W  # already flat: no copy (and no second validation of the poses)
    fields = {}
    for k in ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT"):
        v = getattr(bd, k)
        tail = v.shape[-2:] if k in ("g0", "gT") else v.shape[-1:]
        fields[k] = v.expand(batch + tail).reshape((B,) + tail)
    return Boundary(**fields), W.expand(batch + (6, 6)).reshape(B, 6, 6)


def _completion64(gen, out: dict, bd: Boundary, fit_T: bool = False, reorthonormalize: bool = True):
    """Float64 ``(a0, a0_of, M, c, T, g_rel)`` of the head output: ``a = a0_of(T) + c @ M``
    (completion is affine in ``c``; its boundary part depends on T; ``a0_of(T, idx)`` for a subset
    ``idx`` of the problems), ``a0 = a0_of(T)`` at the network's T, ``g_rel`` the goal relative to
    the start, re-orthonormalised (``exp(log(.))`` in float64) unless ``reorthonormalize`` is False
    (:func:`~se3gym.generator.refine.gauss_newton` does it itself). ``fit_T``: ``a0_of`` as the
    fitted Laurent form (:func:`_laurent_in_T`, for many evaluations at other T), else the exact
    completion."""
    f64 = torch.float64
    g_rel = bd.relative().to(f64)
    if reorthonormalize:
        g_rel = se3.exp(se3.log(g_rel, check=False))
    eye = torch.eye(4, dtype=f64).expand_as(g_rel)
    bd64 = Boundary._trusted(eye, g_rel, *(getattr(bd, k).to(f64) for k in ("xi0", "xiT", "dxi0", "dxiT")))
    T64, log_g64 = out["T"].to(f64), out["log_g"].to(f64)
    c64 = out["c"].to(f64)
    zeros = torch.zeros_like(c64)

    def a0_exact(T: Tensor, idx: Tensor | None = None) -> Tensor:
        if idx is None:
            return gen.coefficients(zeros, bd64, T, log_g64)
        sub = Boundary._trusted(*(getattr(bd64, k)[idx] for k in ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT")))
        return gen.coefficients(zeros[idx], sub, T, log_g64[idx])  # (bd64 was checked: no second validation)

    a0_of = _laurent_in_T(a0_exact, T64, gen.cfg.s, gen.cfg.limits.T_max) if fit_T else a0_exact
    a0 = a0_exact(T64)
    return a0, a0_of, coefficient_map(gen, bd64, T64, log_g64, a0), c64, T64, g_rel


def coefficient_map(gen, bd64: Boundary, T64: Tensor, log_g64: Tensor, a0: Tensor) -> Tensor:
    """The (n_c, n+1) float64 map ``M`` of ``a = a0 + c @ M`` (completion is affine in the head
    output ``c``, with the same map for every problem): the homogeneous completion map for the
    hard variant, else probed with unit vectors on the first problem."""
    if gen.cfg.variant == "hard":
        return homogeneous(gen.cfg.degree, gen.cfg.s, a0).T
    n_c = gen.net.cfg.n_out
    probe = torch.zeros(n_c, 6, n_c, dtype=a0.dtype)
    probe[:, 0, :] = torch.eye(n_c, dtype=a0.dtype)
    first = Boundary._trusted(*(getattr(bd64, k)[:1] for k in ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT")))
    return gen.coefficients(probe, first, T64[:1].expand(n_c), log_g64[:1])[:, 0, :] - a0[:1, 0, :]


_FIT_T = (0.5, 0.7, 1.0, 1.4, 2.0, 2.8)  # durations [s] at which the Laurent form is fitted


@lru_cache(maxsize=8)
def _laurent_basis(s: int) -> tuple[Tensor, Tensor]:
    """The powers ``T^-1 .. T^(s-1)`` of :func:`_laurent_in_T` and the pseudo-inverse (P, n_fit) of
    their values at :data:`_FIT_T` (float64): the fit is one product."""
    powers = torch.arange(-1, s, dtype=torch.float64)
    V = torch.tensor(_FIT_T, dtype=torch.float64)[:, None] ** powers
    return powers, torch.linalg.pinv(V)


def _laurent_in_T(a0_exact, T: Tensor, s: int, T_max: float):
    """A fast ``a0_of(T, idx)`` equal to ``a0_exact``: with the boundary data fixed the completed
    coefficients at ``c = 0`` are a Laurent polynomial in T (the twist derivative data enter the
    normalised coefficients as ``T^k xi^(k)``, the flat prior through ``log(g) / T``), fitted once
    per problem at :data:`_FIT_T` (least squares) with powers ``T^-1 .. T^(s-1)`` (one more than the
    form needs) and checked at the network's T and at both ends of ``[T_EPS, T_max]``; where the check fails (a
    model whose completion has another form) the exact map is returned instead. The fit agrees to
    ~1e-11 relative; ``a0_of.exact`` is the exact map (for the final coefficients).
    """
    powers, pinv = _laurent_basis(s)
    n_fit = len(_FIT_T)
    checks = torch.stack((T, torch.full_like(T, T_EPS), torch.full_like(T, T_max)))  # (3, B)
    B = T.shape[0]
    # every sample and check in one completion call (the batch repeated: one call costs as much as a few)
    Ts = torch.cat((torch.tensor(_FIT_T, dtype=T.dtype).repeat_interleave(B), checks.flatten()))
    values = a0_exact(Ts, torch.arange(B).repeat(n_fit + 3)).reshape((n_fit + 3, B) + (6, -1))
    A = torch.einsum("pf,fbij->pbij", pinv, values[:n_fit])  # the least-squares fit, (P, B, 6, n+1)

    def a0_fit(Tv: Tensor, idx: Tensor | None = None) -> Tensor:
        Ai = A if idx is None else A[:, idx]
        return torch.einsum("pb,pbij->bij", Tv[None, :] ** powers[:, None], Ai)

    exact = values[n_fit:]  # (3, B, 6, n+1): the checks, all at once
    fit = torch.einsum("pkb,pbij->kbij", checks[None] ** powers[:, None, None], A)
    scale = exact.flatten(1).abs().amax(1).clamp_min(1.0)
    if not bool(((fit - exact).flatten(1).abs().amax(1) <= 1e-9 * scale).all()):
        return a0_exact
    a0_fit.exact = a0_exact
    a0_fit.laurent = (powers, A)  # (P,), (P, B, 6, n+1): what the compiled polish evaluates
    return a0_fit


def _setup64(gen, out: dict, bd: Boundary) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Float64 ``(a0, M, c, T, g_rel)``: :func:`_completion64` at the network's duration."""
    a0, _, M, c64, T64, g_rel = _completion64(gen, out, bd)
    return a0, M, c64, T64, g_rel


def _refine(gen, out: dict, bd: Boundary, W: Tensor, tol: float, max_iter: int, jacobian: str = "linearized",
            polish_iterations: int = 0, free_T: bool = False, alpha_t: float = DEFAULT_ALPHA_T):
    """Gauss-Newton on the head output ``c`` in float64 (see :mod:`se3gym.generator.refine`), after
    ``polish_iterations`` energy-polish steps (:mod:`se3gym.generator.polish`) if > 0, with the
    duration a variable too when ``free_T`` (objective ``J_s + alpha_t T``).

    Returns:
        ``(RefineResult, T)``: T (B,) float64 the (possibly changed) durations.
    """
    # the goal as is: the polish and the pose refinement re-orthonormalise it themselves
    a0, a0_of, M, c64, T64, g_rel = _completion64(gen, out, bd, fit_T=free_T and polish_iterations > 0,
                                                  reorthonormalize=False)
    W64 = metrics.regularize(W.to(torch.float64))  # a float32 metric is symmetric only to float32 rounding
    e0 = None
    if polish_iterations > 0:
        from se3gym.generator.polish import polish_phases

        # two phases: the unconstrained optimum first, then from there with the limit penalty (started
        # at the network's plan, the penalised iteration stalled further from the optimum: on the WCB
        # benchmark problems 1.13x against 1.08x the optimizer's objective, batched)
        pol = polish_phases(a0, M, c64, T64, g_rel, W64, gen.cfg.s, gen.cfg.n_steps, (None, gen.cfg.limits),
                            iterations=polish_iterations, a0_of_T=a0_of if free_T else None, alpha_t=alpha_t,
                            T_bounds=(T_EPS, gen.cfg.limits.T_max), rtol=POLISH_RTOL)
        c64, e0 = pol.c, pol.initial_pose_error
        if free_T:
            T64 = pol.T
            a0 = getattr(a0_of, "exact", a0_of)(T64)  # the boundary data exact again
    res = gauss_newton(a0, M, c64, T64, g_rel, W64, gen.cfg.n_steps, tol=tol, max_iter=max_iter, jacobian=jacobian)
    if e0 is not None:
        res.initial_error = e0  # the network's own pose error, before the polish moved it
    return res, T64


@dataclass
class Proposal:
    """The generator's free coefficients and raw duration for a batch of problems (batch ``...``).

    Attributes:
        gen: the generator that made it (its ``coefficients`` completes ``c``).
        c: (..., 6, n_out) free-coefficient head output, prior included [twist units]; refined when
            the proposal was made with ``refine=True``.
        tau: (...) raw duration; ``T = duration(tau, T_EPS, limits.T_max)`` [s].
        boundary: the problems, from I to ``g0^-1 gT`` (batch ``...``).
        log_g: (..., 6) log of the relative pose (the prior's input).
        info: the :class:`PlanInfo` of the call (pose errors, refinement iterations, flags).
    """

    gen: object
    c: Tensor
    tau: Tensor
    boundary: Boundary
    log_g: Tensor
    info: PlanInfo | None = None

    @property
    def T(self) -> Tensor:
        """(...) durations [s]."""
        return _duration(self.tau, T_EPS, self.gen.cfg.limits.T_max)

    @torch.no_grad()
    def plan(self, dc: Tensor | None = None, dtau: Tensor | float = 0.0) -> TwistPolynomial:
        """The completed plan (batch ``...``, from I) with residuals ``dc`` (broadcast to ``c``) on
        the coefficients and ``dtau`` on the raw duration; boundary twist data stay exact."""
        c = self.c if dc is None else self.c + torch.as_tensor(dc).to(self.c)
        tau = self.tau + dtau
        T = _duration(tau, T_EPS, self.gen.cfg.limits.T_max)
        a = self.gen.coefficients(c, self.boundary, T, self.log_g)
        return TwistPolynomial._trusted(a, T.expand(a.shape[:-2]))


@torch.no_grad()
def propose(gen, boundary: Boundary, W: Tensor, refine: bool | str = False, *, tol: float = 1e-10,
            max_iter: int = 20, warn: bool = True, jacobian: str = "linearized",
            polish_iterations: int | None = None, alpha_t: float = DEFAULT_ALPHA_T) -> Proposal:
    """The network's ``(c, tau)`` for a batch of problems, as a :class:`Proposal`.

    The same checks, distribution flags and (with ``refine``) the same Gauss-Newton refinement of
    ``c`` as :func:`plan`, which takes the same arguments; ``propose(...).plan()`` equals
    ``plan(...)``. The proposal's batch is the broadcast of ``boundary`` and ``W``.
    """
    return _propose(gen, boundary, W, refine, tol, max_iter, warn, jacobian, measure=True,
                    polish_iterations=polish_iterations, alpha_t=alpha_t)


def _refine_mode(refine) -> str | None:
    if refine is False or refine is None:
        return None
    if refine is True or refine == "pose":
        return "pose"
    if refine in ("energy", "optimal", "fast"):
        return refine
    raise ValueError(f"refine must be False, True, 'pose', 'energy', 'optimal' or 'fast', got {refine!r}")


def _propose(gen, boundary: Boundary, W: Tensor, refine, tol: float, max_iter: int, warn: bool,
             jacobian: str, measure: bool, polish_iterations: int | None = None,
             alpha_t: float = DEFAULT_ALPHA_T) -> Proposal:
    """:func:`propose`; with ``measure=False`` and no refinement the raw pose error is not
    integrated and ``info`` is None (what :func:`plan` without ``return_info`` needs)."""
    t0 = time.perf_counter()
    mode = _refine_mode(refine)
    if polish_iterations is None:
        polish_iterations = FAST_POLISH_ITERATIONS if mode == "fast" else POLISH_ITERATIONS
    if mode == "fast":  # the "optimal" polish on its budget: from here on the same mode
        mode = "optimal"
    n_polish = polish_iterations
    if not isinstance(n_polish, int) or isinstance(n_polish, bool) or n_polish < 1:
        raise ValueError(f"polish_iterations must be an int >= 1, got {polish_iterations!r}")
    batch, summary = _check(boundary, W, gen.cfg.embed_delta)
    bd_f, W_f = _flatten(boundary, W, batch)
    fast = None
    if summary is not None:  # the compiled passes: metric, then relative pose, features and flags
        z, cond = summary[0].expand(batch + (21,)).reshape(-1, 21), summary[1].expand(batch).reshape(-1)
        lo, hi, _, bounds = _flag_tables(gen, W.dtype, W.device)
        fast = _feature_kernels.inputs(gen, bd_f, W_f, z, cond, lo, hi, bounds, 1.0 + BOUNDARY_SLACK)
    if fast is None:
        g_goal = bd_f.relative()  # (B, 4, 4) the goal from I, used twice below
        f = features(bd_f, W_f, gen.cfg.embed_delta, g_goal)
        flags = distribution_flags(gen, bd_f, W_f, f)
    else:
        f, flags, g_goal = fast
    flags = {k: m.reshape(batch) for k, m in flags.items()}
    ood = _warn_ood(flags, batch, W.device, warn)
    out = gen.raw(bd_f, W_f, f, g_goal)
    c, B, info = out["c"], W_f.shape[0], None
    errors = None
    if mode and B:
        res, T_new = _refine(gen, out, bd_f, W_f, tol, max_iter, jacobian,
                             polish_iterations=n_polish if mode in ("energy", "optimal") else 0,
                             free_T=mode == "optimal", alpha_t=alpha_t)
        c = res.c.to(c.dtype)
        if mode == "optimal":  # the polish moved T: the raw duration follows (T < T_max: invertible)
            out["T"] = T_new.to(c.dtype)
            out["tau"] = inverse_softplus((out["T"] - T_EPS).clamp_min(1e-12)).to(c.dtype)
        errors = res.initial_error.to(c.dtype), res.pose_error.to(c.dtype), res.iterations, res.converged
        if warn and not bool(res.converged.all()):
            bad = ~res.converged
            warnings.warn(f"{int(bad.sum())} of {bad.numel()} refined plans did not reach the pose tolerance {tol:g} "
                          f"in {max_iter} iterations (largest pose error {float(res.pose_error[bad].max()):.3g}); "
                          "raise max_iter or see PlanInfo.converged", RefinementWarning, stacklevel=4)
    elif measure:
        poly = TwistPolynomial.from_normalized(gen.coefficients(c, bd_f, out["T"], out["log_g"]), out["T"])
        raw_err = pose_error(poly.end_pose(gen.cfg.n_steps), g_goal, W_f)
        errors = raw_err, raw_err, torch.zeros(B, dtype=torch.int64), raw_err <= tol
    T = out["T"].reshape(batch)
    if errors is not None:
        raw_err, err, iters, converged = (x.reshape(batch) for x in errors)
        info = PlanInfo(raw_pose_error=raw_err, pose_error=err, iterations=iters, converged=converged, ood=ood,
                        flags=flags, T_at_max=T >= gen.cfg.limits.T_max, refined=mode is not None,
                        polished=mode in ("energy", "optimal"),
                        finite=torch.isfinite(c).all(-1).all(-1).reshape(batch) & torch.isfinite(T),
                        time_ms=1e3 * (time.perf_counter() - t0))
    fields = [getattr(bd_f, k).reshape(batch + getattr(bd_f, k).shape[1:]) for k in ("xi0", "xiT", "dxi0", "dxiT")]
    eye = torch.eye(4, dtype=bd_f.dtype, device=W.device).expand(batch + (4, 4))
    rel = Boundary._trusted(eye, g_goal.reshape(batch + (4, 4)), *fields)  # bd_f was checked
    return Proposal(gen=gen, c=c.reshape(batch + c.shape[1:]), tau=out["tau"].reshape(batch), boundary=rel,
                    log_g=out["log_g"].reshape(batch + (6,)), info=info)
