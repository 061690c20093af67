"""Synthetic boundary-value problems for training and benchmarks (paper, Results: Dataset Generation).

A problem is the relative pose ``g = g0^-1 gT`` (left invariance: the problem from ``g0`` to ``gT``
is the problem from ``I`` to ``g``), the boundary twists ``xi0, xiT`` and twist derivatives
``dxi0, dxiT``, and a left-invariant metric ``W``. Sampling, per (metric family, motion phase):

- rotation of ``g`` uniform (Haar) on SO(3); translation uniform in a ball or box (``DataConfig``);
- boundary twist data uniform in the ball of radius ``boundary_fraction`` times the limits, angular
  and linear parts separately, then clamped by phase: ``RR`` all zero; ``RM`` one end zero, which
  end drawn at random per problem; ``MM`` both ends moving;
- each base problem comes with ``perturbed_copies`` small perturbations (pose, moving-end twists,
  duration hint) and, with ``reverse_pairs``, each of those with its exact time reversal;
- metrics from ``metrics.sample``; ill-conditioned ones (condition number > ``max_condition``)
  are redrawn; the two difficulty scores are stored with each problem.

Time reversal is exact: the reversed problem runs gT -> g0 with ``xi_rev(t) = -xi(T - t)``, so
``g_rev = g^-1``, ``xi0_rev = -xiT``, ``xiT_rev = -xi0``, ``dxi0_rev = +dxiT``, ``dxiT_rev = +dxi0``.
Storage on disk is in :mod:`se3gym.generator.data_io`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Optional

import torch
from torch import Tensor

from se3gym.geometry import metrics, se3, so3
from se3gym.problem import Limits

PHASES: tuple[str, ...] = ("RR", "RM", "MM")
FAMILIES: tuple[str, ...] = tuple(metrics.FAMILIES)
SPLITS: tuple[str, ...] = ("train", "val", "test")


@dataclass(frozen=True, kw_only=True)
class DataConfig:
    """Sampling ranges of the problem generator.

    Attributes:
        translation_region: ``"ball"`` (uniform in a ball) or ``"box"`` (uniform in a cube).
        translation_scale: ball radius or cube half-width of the relative translation [m].
        limits: dynamic limits; boundary twist data are drawn inside them.
        boundary_fraction: boundary twists and twist derivatives are drawn uniformly in the ball of
            radius ``boundary_fraction * bound`` (angular and linear separately) [-], in (0, 1].
        reverse_pairs: store each problem together with its exact time reversal.
        perturbed_copies: perturbed copies stored next to each base problem [-].
        perturb_rotation: std of the rotation perturbation ``g exp(delta)`` [rad].
        perturb_translation: std of the translation perturbation [m].
        perturb_twist: std of the twist / twist-derivative perturbation at moving ends, as a
            fraction of the bound [-]; perturbed data are clamped back into the sampling ball.
        perturb_time: the duration hint of a perturbed copy is scaled by ``1 + U(-p, p)`` [-].
        max_condition: metrics with a larger spectral condition number are redrawn [-].
        split_fractions: train / val / test fractions of each (family, phase) [-]; sum to 1.
    """

    translation_region: str = "ball"
    translation_scale: float = 3.0
    limits: Limits = field(default_factory=Limits)
    boundary_fraction: float = 0.5
    reverse_pairs: bool = True
    perturbed_copies: int = 1
    perturb_rotation: float = 0.02
    perturb_translation: float = 0.02
    perturb_twist: float = 0.02
    perturb_time: float = 0.05
    max_condition: float = 1.0e3
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)

    def __post_init__(self) -> None:
        if self.translation_region not in ("ball", "box"):
            raise ValueError(f"translation_region must be 'ball' or 'box', got {self.translation_region!r}")
        if not isinstance(self.limits, Limits):
            raise ValueError(f"limits must be a Limits, got {type(self.limits).__name__}")
        if not 0.0 < self.boundary_fraction <= 1.0:
            raise ValueError(f"boundary_fraction must be in (0, 1], got {self.boundary_fraction}")
        if not isinstance(self.perturbed_copies, int) or self.perturbed_copies < 0:
            raise ValueError(f"perturbed_copies must be an int >= 0, got {self.perturbed_copies!r}")
        if not self.max_condition > 1.0:
            raise ValueError(f"max_condition must be > 1, got {self.max_condition}")
        for name in ("translation_scale",):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ValueError(f"{name} must be finite and > 0, got {getattr(self, name)}")
        for name in ("perturb_rotation", "perturb_translation", "perturb_twist", "perturb_time"):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {getattr(self, name)}")
        if self.perturb_time >= 1.0:
            raise ValueError(f"perturb_time must be < 1, got {self.perturb_time}")
        fr = tuple(float(x) for x in self.split_fractions)
        if len(fr) != 3 or min(fr) < 0 or abs(sum(fr) - 1.0) > 1e-9:
            raise ValueError(f"split_fractions must be three numbers >= 0 summing to 1, got {self.split_fractions}")
        object.__setattr__(self, "split_fractions", fr)

    @property
    def group_size(self) -> int:
        """Problems stored per base problem: (1 + perturbed copies) x (2 with reversal)."""
        return (1 + self.perturbed_copies) * (2 if self.reverse_pairs else 1)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DataConfig":
        d = dict(d)
        d["limits"] = Limits(**{**d["limits"], "lambda_d": tuple(d["limits"]["lambda_d"])})
        d["split_fractions"] = tuple(d["split_fractions"])
        return cls(**d)


_TENSORS = ("g", "xi0", "xiT", "dxi0", "dxiT", "W", "family", "phase", "score_metric",
            "score_rate", "reversed", "perturbed", "group")


@dataclass(frozen=True)
class ProblemSet:
    """A batch of N boundary-value problems (all tensors share the leading dim N).

    Attributes:
        g: (N, 4, 4) relative pose ``g0^-1 gT`` [m for the translation].
        xi0, xiT: (N, 6) boundary twists at t = 0 and t = T [rad/s, m/s].
        dxi0, dxiT: (N, 6) boundary twist derivatives [rad/s^2, m/s^2].
        W: (N, 6, 6) left-invariant metric.
        family: (N,) int64 index into ``FAMILIES``.
        phase: (N,) int64 index into ``PHASES``.
        score_metric: (N,) spectral condition number of W [-].
        score_rate: (N,) boundary-rate score [-] (see :func:`rate_score`).
        reversed: (N,) bool, the exact time reversal of the problem stored just before it.
        perturbed: (N,) bool, a perturbed copy.
        group: (N,) int64 index of the base problem (problems of one group share W).
        T_hint: (N,) heuristic duration [s] (``Limits.duration_hint``, perturbed), or None.
    """

    g: Tensor
    xi0: Tensor
    xiT: Tensor
    dxi0: Tensor
    dxiT: Tensor
    W: Tensor
    family: Tensor
    phase: Tensor
    score_metric: Tensor
    score_rate: Tensor
    reversed: Tensor
    perturbed: Tensor
    group: Tensor
    T_hint: Optional[Tensor] = None

    def __post_init__(self) -> None:
        n = self.g.shape[0]
        for name in _TENSORS + ("T_hint",):
            t = getattr(self, name)
            if t is not None and (not isinstance(t, Tensor) or t.shape[:1] != (n,)):
                raise ValueError(f"ProblemSet.{name} must be a tensor with leading dim {n}")

    def __len__(self) -> int:
        return self.g.shape[0]

    def __getitem__(self, idx) -> "ProblemSet":
        """Index every tensor with ``idx`` (int, slice, index tensor or mask); keeps the batch dim."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1) if idx != -1 else slice(-1, None)
        return ProblemSet(**{k: (v[idx] if v is not None else None) for k, v in self.tensors().items()})

    def tensors(self) -> dict[str, Optional[Tensor]]:
        """The fields by name (the on-disk layout)."""
        return {name: getattr(self, name) for name in _TENSORS + ("T_hint",)}

    @property
    def family_names(self) -> list[str]:
        return [FAMILIES[i] for i in self.family.tolist()]

    @property
    def phase_names(self) -> list[str]:
        return [PHASES[i] for i in self.phase.tolist()]

    def boundary(self):
        """The problems as a batched ``se3gym.trajectory.Boundary`` from ``g0 = I`` to ``gT = g``."""
        from se3gym.trajectory import Boundary

        eye = torch.eye(4, dtype=self.g.dtype).expand_as(self.g).clone()
        return Boundary(g0=eye, gT=self.g, xi0=self.xi0, xiT=self.xiT, dxi0=self.dxi0, dxiT=self.dxiT)

    @staticmethod
    def cat(sets: list["ProblemSet"]) -> "ProblemSet":
        """Concatenate along the batch dim (group indices are offset to stay distinct)."""
        if not sets:
            raise ValueError("ProblemSet.cat needs at least one set")
        out: dict[str, Optional[Tensor]] = {}
        offset, groups = 0, []
        for s in sets:
            groups.append(s.group + offset)
            offset += int(s.group.max()) + 1 if len(s) else 0
        for name in _TENSORS + ("T_hint",):
            parts = [getattr(s, name) for s in sets]
            out[name] = None if any(p is None for p in parts) else torch.cat(parts)
        out["group"] = torch.cat(groups)
        return ProblemSet(**out)


def split(n: int, weights) -> list[int]:
    """``n`` split over cells in proportion to ``weights`` (largest remainders, ties to the first
    cells; equal weights: ``n // len`` each, the first ``n % len`` cells one more)."""
    w = [float(x) for x in weights]
    total = sum(w)
    if not w or total <= 0:
        raise ValueError(f"split needs weights with a positive sum, got {weights!r}")
    quota = [n * x / total for x in w]
    k = [int(math.floor(q + 1e-9)) for q in quota]
    order = sorted(range(len(w)), key=lambda i: (-(quota[i] - k[i]), i))
    for i in order[:n - sum(k)]:
        k[i] += 1
    return k


def rate_score(xi0: Tensor, xiT: Tensor, dxi0: Tensor, dxiT: Tensor, limits: Limits) -> Tensor:
    """Boundary-rate difficulty score (paper, Metric difficulty) [-].

    ``max_end r(xi) + max_end r(dxi)``, where ``r`` is the larger of the angular and linear norms
    divided by their bounds: 0 for rest-to-rest, at most 2 inside the limits.

    Args:
        xi0, xiT, dxi0, dxiT: (..., 6) boundary data.

    Returns:
        (...) score.
    """
    r_v = torch.maximum(limits.normalized_rates(xi0, 0), limits.normalized_rates(xiT, 0)).amax(-1)
    r_a = torch.maximum(limits.normalized_rates(dxi0, 1), limits.normalized_rates(dxiT, 1)).amax(-1)
    return r_v + r_a


def _uniform_ball(n: int, dim: int, radius: float, gen: torch.Generator, dtype: torch.dtype) -> Tensor:
    """(n, dim) points uniform in the ball of ``radius``: Gaussian direction, radius u^(1/dim)."""
    d = torch.randn(n, dim, generator=gen, dtype=dtype)
    d = d / d.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(dtype).tiny)
    r = torch.rand(n, 1, generator=gen, dtype=dtype) ** (1.0 / dim)
    return radius * r * d


def _twists(n: int, order: int, cfg: DataConfig, gen: torch.Generator, dtype: torch.dtype) -> Tensor:
    """(n, 6) twist derivatives of ``order`` uniform in the scaled limit balls."""
    b_w, b_v = cfg.limits.bounds(order)
    f = cfg.boundary_fraction
    return torch.cat((_uniform_ball(n, 3, f * b_w, gen, dtype), _uniform_ball(n, 3, f * b_v, gen, dtype)), -1)


def _clamp_rates(x: Tensor, order: int, cfg: DataConfig) -> Tensor:
    """Scale angular and linear parts radially back into the sampling balls."""
    r = cfg.limits.normalized_rates(x, order) / cfg.boundary_fraction  # (..., 2)
    scale = 1.0 / r.clamp(min=1.0)
    return torch.cat((x[..., :3] * scale[..., :1], x[..., 3:] * scale[..., 1:]), -1)


def _metrics(family: str, n: int, cfg: DataConfig, gen: torch.Generator, dtype: torch.dtype) -> Tensor:
    """(n, 6, 6) metrics of ``family`` (body units) with condition number <= ``max_condition``."""
    return metrics.sample(family, n, generator=gen, dtype=dtype, max_cond=cfg.max_condition)


def sample_base(family: str, phase: str, n: int, cfg: DataConfig, gen: torch.Generator,
                dtype: torch.dtype = torch.float64) -> dict[str, Tensor]:
    """Draw ``n`` independent base problems: dict of g, xi0, xiT, dxi0, dxiT, W, T_hint."""
    if family not in FAMILIES:
        raise ValueError(f"unknown metric family {family!r}; expected one of {FAMILIES}")
    if phase not in PHASES:
        raise ValueError(f"unknown motion phase {phase!r}; expected one of {PHASES}")
    R = so3.sample_uniform(n, generator=gen, dtype=dtype)
    if cfg.translation_region == "ball":
        d = _uniform_ball(n, 3, cfg.translation_scale, gen, dtype)
    else:
        d = cfg.translation_scale * (2.0 * torch.rand(n, 3, generator=gen, dtype=dtype) - 1.0)
    g = torch.zeros(n, 4, 4, dtype=dtype)
    g[:, :3, :3], g[:, :3, 3], g[:, 3, 3] = R, d, 1.0
    xi0, xiT = _twists(n, 0, cfg, gen, dtype), _twists(n, 0, cfg, gen, dtype)
    dxi0, dxiT = _twists(n, 1, cfg, gen, dtype), _twists(n, 1, cfg, gen, dtype)
    start_moves, end_moves = phase_mask(phase, n, gen)
    W = _metrics(family, n, cfg, gen, dtype)
    zero = torch.zeros((), dtype=dtype)
    return {
        "g": g, "xi0": torch.where(start_moves, xi0, zero), "xiT": torch.where(end_moves, xiT, zero),
        "dxi0": torch.where(start_moves, dxi0, zero), "dxiT": torch.where(end_moves, dxiT, zero),
        "W": W, "T_hint": cfg.limits.duration_hint(g),
    }


def phase_mask(phase: str, n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """(n, 1) bool masks of the moving ends in ``phase``: (start moves, end moves)."""
    ones = torch.ones(n, 1, dtype=torch.bool)
    if phase == "RR":
        return ~ones, ~ones
    if phase == "MM":
        return ones, ones
    start_rests = torch.rand(n, 1, generator=gen) < 0.5  # RM: which end rests, per problem
    return ~start_rests, start_rests


def perturb(p: dict[str, Tensor], cfg: DataConfig, gen: torch.Generator) -> dict[str, Tensor]:
    """A small perturbation of problems ``p``: pose ``g exp(delta)``, twist data at moving ends
    (rest ends stay exactly at rest, so the phase is kept), duration hint; W is kept."""
    g = p["g"]
    n, dtype = g.shape[0], g.dtype
    delta = torch.cat((cfg.perturb_rotation * torch.randn(n, 3, generator=gen, dtype=dtype),
                       cfg.perturb_translation * torch.randn(n, 3, generator=gen, dtype=dtype)), -1)
    out = {"g": g @ se3.exp(delta), "W": p["W"]}
    for name, order in (("xi0", 0), ("xiT", 0), ("dxi0", 1), ("dxiT", 1)):
        x = p[name]
        moving = (x != 0).any(-1, keepdim=True)
        b_w, b_v = cfg.limits.bounds(order)
        noise = cfg.perturb_twist * torch.randn(n, 6, generator=gen, dtype=dtype)
        noise = noise * torch.tensor([b_w] * 3 + [b_v] * 3, dtype=dtype)
        out[name] = torch.where(moving, _clamp_rates(x + noise, order, cfg), x)
    u = 2.0 * torch.rand(n, generator=gen, dtype=dtype) - 1.0
    out["T_hint"] = (p["T_hint"] * (1.0 + cfg.perturb_time * u)).clamp(max=cfg.limits.T_max)
    return out


def reverse(p: dict[str, Tensor]) -> dict[str, Tensor]:
    """Exact time reversal of problems ``p`` (see the module docstring); W and T_hint are kept."""
    return {
        "g": se3.inverse(p["g"]), "xi0": -p["xiT"], "xiT": -p["xi0"], "dxi0": p["dxiT"].clone(),
        "dxiT": p["dxi0"].clone(), "W": p["W"], "T_hint": p["T_hint"],
    }


def reverse_twist(poly):
    """The time-reversed plan ``xi_rev(t) = -xi(T - t)`` of a ``TwistPolynomial`` (same T).

    In normalized time ``u = t / T``:
    ``-sum_j a_j (1 - u)^j = sum_k (-sum_{j>=k} a_j C(j, k) (-1)^k) u^k``.
    Starting at ``I``, the reversed plan passes through ``g(T)^-1 g(T - t)``.
    """
    from se3gym.trajectory import TwistPolynomial

    a = poly.normalized  # (..., 6, n + 1)
    n1 = a.shape[-1]
    M = torch.tensor([[-math.comb(j, k) * (-1.0) ** k for k in range(n1)] for j in range(n1)], dtype=a.dtype)
    return TwistPolynomial.from_normalized(a @ M, poly.T)  # M[j, k] = -C(j, k) (-1)^k


def sample_problems(family: str, phase: str, n: int, cfg: DataConfig | None = None,
                    generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64) -> ProblemSet:
    """Draw ``n`` problems of one (metric family, motion phase) as groups of related problems.

    Each group is a base problem, its ``perturbed_copies`` perturbations and (``reverse_pairs``)
    the time reversal of each, stored next to each other; the last group may be cut at ``n``.

    Args:
        family: metric family name (``FAMILIES``).
        phase: ``"RR"``, ``"RM"`` or ``"MM"``.
        n: number of problems.
        cfg: sampling ranges (defaults to ``DataConfig()``).
        generator: seeded torch generator; the draw is a function of its state only.
        dtype: float32 or float64.

    Returns:
        A :class:`ProblemSet` of length ``n``.
    """
    cfg = DataConfig() if cfg is None else cfg
    if not isinstance(n, int) or n < 0:
        raise ValueError(f"n must be an int >= 0, got {n!r}")
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    gen = torch.Generator().manual_seed(0) if generator is None else generator
    k = cfg.group_size
    n_base = -(-n // k)
    base = sample_base(family, phase, max(n_base, 1), cfg, gen, dtype)
    members = [(base, False, False)] + [(perturb(base, cfg, gen), True, False) for _ in range(cfg.perturbed_copies)]
    if cfg.reverse_pairs:
        members = [m for p, pert, _ in members for m in ((p, pert, False), (reverse(p), pert, True))]
    keys = ("g", "xi0", "xiT", "dxi0", "dxiT", "W", "T_hint")
    fields = {key: torch.stack([m[0][key] for m in members], 1).flatten(0, 1)[:n] for key in keys}
    m_count = len(members)
    flags = torch.tensor([[pert, rev] for _, pert, rev in members], dtype=torch.bool)
    flags = flags.expand(n_base if n_base else 1, m_count, 2).flatten(0, 1)[:n]
    group = torch.arange(max(n_base, 1)).repeat_interleave(m_count)[:n]
    return ProblemSet(
        **fields,
        family=torch.full((n,), FAMILIES.index(family), dtype=torch.int64),
        phase=torch.full((n,), PHASES.index(phase), dtype=torch.int64),
        score_metric=metrics.condition_number(fields["W"]) if n else torch.zeros(0, dtype=dtype),
        score_rate=rate_score(fields["xi0"], fields["xiT"], fields["dxi0"], fields["dxiT"], cfg.limits),
        reversed=flags[:, 1].clone(),
        perturbed=flags[:, 0].clone(),
        group=group,
    )
