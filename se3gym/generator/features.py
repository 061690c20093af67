"""The network's inputs and the distribution flags: what a problem looks like to the generator.

:func:`features` lays out a problem (relative pose, boundary twists, metric embedding) as the
network's input vector; :func:`distribution_flags` says which problems lie outside the training
distribution. Both sit below the network (``model``) and the planning pipeline (``plan``), which
import them; nothing here imports either.
"""
from __future__ import annotations

import torch
from torch import Tensor

from se3gym._checks import broadcast_shapes
from se3gym.generator import _feature_kernels
from se3gym.geometry import metrics, se3
from se3gym.problem import BOUNDARY_SLACK
from se3gym.trajectory import Boundary, _kernels

__all__ = ["distribution_flags", "features"]

# feature slices of `features` checked by `distribution_flags`
_GROUPS = {"relative_pose": slice(0, 15), "boundary_twists": slice(15, 39), "metric": slice(39, 60)}


def features(boundary: Boundary, W: Tensor, delta: float = 1e-6, g_rel: Tensor | None = None,
             embedding: Tensor | None = None) -> Tensor:
    """Network inputs ``(..., N_FEATURES)`` of problems ``boundary`` under metrics ``W``.

    Layout (see ``network.TOKENS``): ``R[:, :2]`` row-major (6) and translation (3) of the relative
    pose; ``log(g)`` (6); ``xi0, xiT, dxi0, dxiT`` (24); ``metrics.embed(W, delta)`` (21).
    ``g_rel``: the relative pose ``boundary.relative()`` if the caller has it; ``embedding``:
    ``metrics.embed(W, delta)`` if the caller has it.
    """
    g = boundary.relative() if g_rel is None else g_rel
    batch = broadcast_shapes(boundary.shape, W.shape[:-2])
    g = g.expand(batch + (4, 4))
    log_g = _kernels.log_poses(g)  # the compiled log where it serves (~20x faster for a few poses)
    parts = [g[..., :3, :2].reshape(batch + (6,)), g[..., :3, 3], se3.log(g, check=False) if log_g is None else log_g]
    parts += [x.expand(batch + (6,)) for x in (boundary.xi0, boundary.xiT, boundary.dxi0, boundary.dxiT)]
    z = _feature_kernels.embed(W, delta) if embedding is None else embedding  # compiled where it serves
    parts.append((metrics.embed(W, delta) if z is None else z).expand(batch + (21,)))
    return torch.cat(parts, -1)



def distribution_flags(gen, boundary: Boundary, W: Tensor, feats: Tensor | None = None,
                       cond: Tensor | None = None) -> dict[str, Tensor]:
    """Per-problem masks of inputs outside the training distribution.

    - ``relative_pose``, ``boundary_twists``, ``metric``: a feature of that group lies more than
      ``cfg.feature_margin`` of its training range outside the range (``gen.feat_lo/hi``);
    - ``boundary_rates``: boundary twist data beyond the dynamic limits (the sampler stays inside);
    - ``metric_condition``: condition number of W above ``cfg.max_condition``.

    ``feats`` may pass precomputed ``features(boundary, W)``, ``cond`` precomputed
    ``metrics.condition_number(W)``.

    Returns:
        dict of (...) bool tensors (batch = broadcast of boundary and W).
    """
    cfg = gen.cfg
    f = features(boundary, W, cfg.embed_delta) if feats is None else feats
    lo, hi, groups_of, bounds = _flag_tables(gen, f.dtype, f.device)
    outside = (f < lo) | (f > hi)
    # a group is flagged where any of its features is outside: one product with the group indicator
    groups = (outside.to(f.dtype) @ groups_of) > 0
    flags = dict(zip(_GROUPS, groups.unbind(-1)))
    batch = f.shape[:-1]
    n_orders = min(max(cfg.s - 1, 0), 2)  # twists (s >= 2), their derivatives (s = 3)
    if n_orders:  # all boundary vectors of the orders used at once: (..., 2 n, 2) |omega|, |v| over their bounds
        vecs = (boundary.xi0, boundary.xiT, boundary.dxi0, boundary.dxiT)[: 2 * n_orders]
        X = torch.stack(torch.broadcast_tensors(*vecs), -2).unflatten(-1, (2, 3)).norm(dim=-1)
        rates = (X / bounds[: 2 * n_orders] > 1.0 + BOUNDARY_SLACK).flatten(-2).any(-1).expand(batch)
    else:
        rates = torch.zeros(batch, dtype=torch.bool, device=f.device)
    flags["boundary_rates"] = rates
    if cond is None:
        cond = _feature_kernels.condition_number(W)
    flags["metric_condition"] = ((metrics.condition_number(W) if cond is None else cond) > cfg.max_condition).expand(batch)
    return flags


def _flag_tables(gen, dtype: torch.dtype, device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(lo, hi, groups, bounds)`` of :func:`distribution_flags`, cached on the generator (rebuilt
    when its input statistics change): the feature range widened by ``cfg.feature_margin`` of its
    span (an infinite span widens nothing), the (N_FEATURES, n_groups) 0/1 group indicator, and
    the (4, 2) (angular, linear) bounds of ``xi0, xiT, dxi0, dxiT``."""
    cfg = gen.cfg
    key = (gen.feat_lo._version, gen.feat_hi._version, gen.feat_lo.data_ptr(), gen.feat_hi.data_ptr(), dtype, device)
    hit = getattr(gen, "_flag_cache", None)
    if hit is None or hit[0] != key or hit[2] is not cfg:
        lo, hi = gen.feat_lo.to(dtype=dtype, device=device), gen.feat_hi.to(dtype=dtype, device=device)
        span = torch.where(torch.isfinite(hi - lo), hi - lo, torch.zeros_like(lo))
        groups = torch.zeros(len(lo), len(_GROUPS), dtype=dtype, device=device)
        for j, sl in enumerate(_GROUPS.values()):
            groups[sl, j] = 1.0
        bounds = torch.tensor([cfg.limits.bounds(k) for k in (0, 0, 1, 1)], dtype=dtype, device=device)
        hit = (key, (lo - cfg.feature_margin * span, hi + cfg.feature_margin * span, groups, bounds), cfg)
        gen._flag_cache = hit
    return hit[1]
