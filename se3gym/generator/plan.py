"""Inference with a trained generator: batched planning, refinement, the distribution check.

``plan(gen, boundary, W, refine=False, return_info=False)`` is what :meth:`Generator.plan` calls:

1. checks the inputs (``ValueError`` naming what is wrong) and flags problems outside the training
   distribution (:func:`distribution_flags`), with an :class:`OutOfDistributionWarning`;
2. runs the network without gradients (its weights in their dtype, the plan in the problem's);
3. with ``refine=True``, runs :func:`se3gym.generator.refine.gauss_newton` in float64 on the head
   output so the terminal pose error ``|log(gT^-1 g_hat_T)|_W^2`` (Magnus-4, ``cfg.n_steps``
   steps) drops to ``tol``; the boundary twist data stay exact (completion);
4. returns the :class:`~se3gym.trajectory.TwistPolynomial` (plans start at I: left invariance),
   and with ``return_info=True`` also a :class:`PlanInfo`.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import torch
from torch import Tensor

from se3gym.geometry import metrics, se3
from se3gym.geometry.metrics import check_metric
from se3gym.generator.refine import gauss_newton
from se3gym.solvers.report import BOUNDARY_SLACK
from se3gym.trajectory import Boundary, TwistPolynomial, pose_error

# feature slices of `model.features` checked by `distribution_flags`
_GROUPS = {"relative_pose": slice(0, 15), "boundary_twists": slice(15, 39), "metric": slice(39, 60)}


class OutOfDistributionWarning(UserWarning):
    """Boundary data or a metric outside what the generator was trained on."""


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
    time_ms: float = 0.0

    @property
    def max_iterations(self) -> int:
        """Iterations of the slowest problem."""
        return int(self.iterations.max()) if self.iterations.numel() else 0


def distribution_flags(gen, boundary: Boundary, W: Tensor, feats: Tensor | None = None) -> dict[str, Tensor]:
    """Per-problem masks of inputs outside the training distribution.

    - ``relative_pose``, ``boundary_twists``, ``metric``: a feature of that group lies more than
      ``cfg.feature_margin`` of its training range outside the range (``gen.feat_lo/hi``);
    - ``boundary_rates``: boundary twist data beyond the dynamic limits (the sampler stays inside);
    - ``metric_condition``: condition number of W above ``cfg.max_condition``.

    ``feats`` may pass precomputed ``model.features(boundary, W)``.

    Returns:
        dict of (...) bool tensors (batch = broadcast of boundary and W).
    """
    from se3gym.generator.model import features

    cfg = gen.cfg
    f = features(boundary, W, cfg.embed_delta) if feats is None else feats
    lo, hi = gen.feat_lo.to(f), gen.feat_hi.to(f)
    span = torch.where(torch.isfinite(hi - lo), hi - lo, torch.zeros_like(lo))
    outside = (f < lo - cfg.feature_margin * span) | (f > hi + cfg.feature_margin * span)
    flags = {name: outside[..., sl].any(-1) for name, sl in _GROUPS.items()}
    batch = f.shape[:-1]
    rates = torch.zeros(batch, dtype=torch.bool, device=f.device)
    lim = cfg.limits
    for order, pair in enumerate(((boundary.xi0, boundary.xiT), (boundary.dxi0, boundary.dxiT))[: max(cfg.s - 1, 0)]):
        for x in pair:
            rates = rates | (lim.normalized_rates(x, order) > 1.0 + BOUNDARY_SLACK).any(-1).expand(batch)
    flags["boundary_rates"] = rates
    flags["metric_condition"] = (metrics.condition_number(W) > cfg.max_condition).expand(batch)
    return flags


def _check(boundary: Boundary, W: Tensor) -> torch.Size:
    if not isinstance(boundary, Boundary):
        raise ValueError(f"boundary must be a se3gym.trajectory.Boundary, got {type(boundary).__name__}")
    check_metric(W)
    if W.dtype != boundary.dtype:
        raise ValueError(f"W has dtype {W.dtype} but the boundary has {boundary.dtype}")
    try:
        return torch.broadcast_shapes(boundary.shape, W.shape[:-2])
    except RuntimeError:
        raise ValueError(f"boundary batch {tuple(boundary.shape)} and W {tuple(W.shape)} do not broadcast") from None


@torch.no_grad()
def plan(gen, boundary: Boundary, W: Tensor, refine: bool = False, return_info: bool = False, *,
         tol: float = 1e-10, max_iter: int = 20, warn: bool = True, jacobian: str = "linearized"):
    """Plan trajectories for a batch of problems (see the module docstring).

    Args:
        gen: a :class:`~se3gym.generator.Generator`.
        boundary: :class:`Boundary` with batch shape ``...`` (float32 or float64).
        W: (..., 6, 6) or (6, 6) SPD metric, same dtype.
        refine: run Gauss-Newton refinement of the terminal pose.
        return_info: also return a :class:`PlanInfo`.
        tol: refinement target for ``|log(gT^-1 g_hat_T)|_W^2``.
        max_iter: refinement iteration limit.
        warn: emit an :class:`OutOfDistributionWarning` when a problem is flagged.
        jacobian: refinement Jacobian, ``"linearized"`` (fast) or ``"autograd"`` (exact, slow).

    Returns:
        ``TwistPolynomial`` (batch ``...``, the problem's dtype, from I), or ``(poly, PlanInfo)``.
    """
    from se3gym.generator.model import features

    t0 = time.perf_counter()
    batch = _check(boundary, W)
    bd_f, W_f = _flatten(boundary, W, batch)
    f = features(bd_f, W_f, gen.cfg.embed_delta)
    flags = {k: m.reshape(batch) for k, m in distribution_flags(gen, bd_f, W_f, f).items()}
    ood = torch.zeros(batch, dtype=torch.bool, device=W.device)
    for m in flags.values():
        ood = ood | m
    if warn and bool(ood.any()):
        names = [k for k, m in flags.items() if bool(m.any())]
        warnings.warn(f"{int(ood.sum())} of {ood.numel()} problems lie outside the generator's training "
                      f"distribution ({', '.join(names)}); the plans may be poor (see PlanInfo.flags)",
                      OutOfDistributionWarning, stacklevel=3)
    out = gen.raw(bd_f, W_f, f)
    a = gen.coefficients(out["c"], bd_f, out["T"], out["log_g"])
    poly = TwistPolynomial.from_normalized(a, out["T"])
    B = W_f.shape[0]
    if refine and B:
        res = _refine(gen, out, bd_f, W_f, tol, max_iter, jacobian)
        a = gen.coefficients(res.c.to(a.dtype), bd_f, out["T"], out["log_g"])
        poly = TwistPolynomial.from_normalized(a, out["T"])
        raw_err = res.initial_error.to(a.dtype)
        err, iters, converged = res.pose_error.to(a.dtype), res.iterations, res.converged
    elif return_info:
        raw_err = pose_error(poly.end_pose(gen.cfg.n_steps), bd_f.relative(), W_f)
        err, iters, converged = raw_err, torch.zeros(B, dtype=torch.int64), raw_err <= tol
    poly = poly.reshape(batch)
    if not return_info:
        return poly
    info = PlanInfo(raw_pose_error=raw_err.reshape(batch), pose_error=err.reshape(batch),
                    iterations=iters.reshape(batch), converged=converged.reshape(batch), ood=ood,
                    flags=flags, T_at_max=(poly.T >= gen.cfg.limits.T_max), refined=bool(refine),
                    finite=torch.isfinite(poly.normalized).all(-1).all(-1),
                    time_ms=1e3 * (time.perf_counter() - t0))
    return poly, info


def _flatten(bd: Boundary, W: Tensor, batch: torch.Size) -> tuple[Boundary, Tensor]:
    """Boundary and W broadcast to ``batch`` and flattened to one dim (B,)."""
    B = batch.numel()
    fields = {}
    for k in ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT"):
        v = getattr(bd, k)
        tail = v.shape[-2:] if k in ("g0", "gT") else v.shape[-1:]
        fields[k] = v.expand(batch + tail).reshape((B,) + tail)
    return Boundary(**fields), W.expand(batch + (6, 6)).reshape(B, 6, 6)


def _refine(gen, out: dict, bd: Boundary, W: Tensor, tol: float, max_iter: int, jacobian: str = "linearized"):
    """Gauss-Newton on the head output ``c`` in float64 (see :mod:`se3gym.generator.refine`)."""
    f64 = torch.float64
    g_rel = se3.exp(se3.log(bd.relative().to(f64), check=False))  # re-orthonormalised in float64
    eye = torch.eye(4, dtype=f64).expand_as(g_rel)
    bd64 = Boundary(eye, g_rel, *(getattr(bd, k).to(f64) for k in ("xi0", "xiT", "dxi0", "dxiT")))
    T64, log_g64 = out["T"].to(f64), out["log_g"].to(f64)
    c64 = out["c"].to(f64)
    a0 = gen.coefficients(torch.zeros_like(c64), bd64, T64, log_g64)
    n_c = c64.shape[-1]
    probe = torch.zeros(n_c, 6, n_c, dtype=f64)
    probe[:, 0, :] = torch.eye(n_c, dtype=f64)
    M = gen.coefficients(probe, bd64[:1], T64[:1].expand(n_c), log_g64[:1])[:, 0, :] - a0[:1, 0, :]
    return gauss_newton(a0, M, c64, T64, g_rel, W.to(f64), gen.cfg.n_steps, tol=tol, max_iter=max_iter,
                        jacobian=jacobian)
