"""The trajectory generator: boundary data and a metric in, a completed twist polynomial out.

``Generator`` wraps :class:`~se3gym.generator.network.TrajectoryNet` with everything around it:

* **features** (:func:`features`): by left invariance only the relative pose ``g = g0^-1 gT``
  matters; the 60 inputs are the 6D rotation (first two columns of R) and the translation of g,
  ``log(g)``, the four boundary vectors and the 21-number metric embedding ``metrics.embed(W)``.
* **structured prior** (:mod:`se3gym.generator.prior`, ``cfg.prior``): the coefficient head predicts
  a correction to the closed-form flat guess and the duration head a correction to the raw duration
  of the rest-to-rest hint, ``tau = softplus^-1(T_hint - eps) + tau_net``.
* **duration map and completion**: ``T = min(softplus(tau) + eps, T_max)``, then per ``variant``:
  ``"hard"`` (the paper's model) completes the ``2 (s-1)`` lowest coefficients from both ends;
  ``"start"`` completes only the start (``a_k = T^k xi0^(k) / k!``), the rest predicted;
  ``"soft"`` predicts all ``n + 1`` coefficients (the boundary data are then a loss term).
  All coefficients are in normalised time ``u = t / T`` (twist units).

Planning, refinement, checkpoints and the distribution check live in :mod:`.plan` and
:mod:`.checkpoint`; this module is the differentiable map used by training.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from se3gym.generator import checkpoint
from se3gym.generator.features import distribution_flags, features  # noqa: F401  (features: also this module's API)
from se3gym.generator.network import N_FEATURES, NetworkConfig, TrajectoryNet
from se3gym.generator.prior import flat_free, flat_free_and_part, homogeneous, inverse_softplus
from se3gym.problem import Limits
from se3gym.trajectory import T_EPS, Boundary, TwistPolynomial, complete_coefficients, n_free
from se3gym.trajectory.completion import _duration

VARIANTS = ("hard", "start", "soft")


def n_outputs(variant: str, degree: int, s: int) -> int:
    """Coefficient vectors the network predicts for ``variant``."""
    if variant == "hard":
        return n_free(degree, s)
    if variant == "start":
        return degree + 1 - (s - 1)
    if variant == "soft":
        return degree + 1
    raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


@dataclass(frozen=True, kw_only=True)
class GeneratorConfig:
    """What a generator is, beyond its weights.

    Attributes:
        s: order (3: minimum jerk).
        degree: polynomial degree n (<= 12).
        variant: ``"hard"`` | ``"start"`` | ``"soft"`` boundary handling (module docstring).
        prior: predict corrections to the flat guess and the duration hint (else to zero / 1.7 s).
        c_scale: scale of the coefficient head's output [twist units].
        network: trunk architecture; its ``n_out`` must be ``n_outputs(variant, degree, s)``.
        limits: dynamic limits (their ``T_max`` is the duration map's upper bound) [SI].
        embed_delta: ridge of the metric embedding (``metrics.embed``).
        n_steps: Magnus-4 steps used by ``plan`` to measure and refine the terminal pose.
        max_condition: metrics with a larger condition number are flagged out of distribution.
        feature_margin: features further than this fraction of their training range outside it
            are flagged out of distribution [-].
    """

    s: int = 3
    degree: int = 12
    variant: str = "hard"
    prior: bool = True
    c_scale: float = 1.0
    network: NetworkConfig = field(default_factory=lambda: NetworkConfig(n_out=9))
    limits: Limits = field(default_factory=Limits)
    embed_delta: float = 1e-6
    n_steps: int = 64
    max_condition: float = 1.0e3
    feature_margin: float = 0.25

    def __post_init__(self) -> None:
        if self.s not in (1, 2, 3):
            raise ValueError(f"s must be 1, 2 or 3, got {self.s!r}")
        if not isinstance(self.degree, int) or not 2 * self.s - 2 <= self.degree <= 12:
            raise ValueError(f"degree must be an int in {2 * self.s - 2}..12, got {self.degree!r}")
        want = n_outputs(self.variant, self.degree, self.s)
        if self.network.n_out != want:
            raise ValueError(f"network.n_out must be {want} for variant {self.variant!r}, degree "
                             f"{self.degree}, s={self.s}; got {self.network.n_out}")
        for name in ("c_scale", "embed_delta", "max_condition", "feature_margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not isinstance(self.n_steps, int) or self.n_steps < 1:
            raise ValueError(f"n_steps must be an int >= 1, got {self.n_steps!r}")

    @classmethod
    def make(cls, *, network: dict | None = None, limits: dict | None = None, **kw) -> "GeneratorConfig":
        """Build from plain values; ``network.n_out`` is filled in from the variant."""
        probe = cls.__dataclass_fields__
        s = kw.get("s", probe["s"].default)
        degree = kw.get("degree", probe["degree"].default)
        variant = kw.get("variant", probe["variant"].default)
        net = dict(network or {})
        net["n_out"] = n_outputs(variant, degree, s)
        lim = dict(limits or {})
        if "lambda_d" in lim:
            lim["lambda_d"] = tuple(lim["lambda_d"])
        return cls(network=NetworkConfig(**net), limits=Limits(**lim), **kw)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["limits"]["lambda_d"] = list(d["limits"]["lambda_d"])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GeneratorConfig":
        d = dict(d)
        net = dict(d.pop("network"))
        net.pop("n_out", None)
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown generator config keys {sorted(unknown)}")
        return cls.make(network=net, limits=d.pop("limits", None), **d)


class Generator(nn.Module):
    """Metric-conditioned trajectory generator (differentiable; see :mod:`.plan` for inference).

    Args:
        cfg: :class:`GeneratorConfig`.

    Buffers ``feat_lo``/``feat_hi`` (N_FEATURES,) hold the per-feature range of the training
    distribution (set with :meth:`set_input_stats`) for the out-of-distribution check.
    """

    def __init__(self, cfg: GeneratorConfig | None = None):
        super().__init__()
        self.cfg = GeneratorConfig() if cfg is None else cfg
        self.net = TrajectoryNet(self.cfg.network)
        if self.cfg.prior:
            nn.init.zeros_(self.net.head_tau.bias)  # start exactly at the duration hint
        self.register_buffer("feat_lo", torch.full((N_FEATURES,), -math.inf))
        self.register_buffer("feat_hi", torch.full((N_FEATURES,), math.inf))

    @property
    def s(self) -> int:
        return self.cfg.s

    @property
    def degree(self) -> int:
        return self.cfg.degree

    def set_input_stats(self, feats: Tensor) -> None:
        """Standardization and training range from a sample of features ``(N, N_FEATURES)``."""
        self.net.set_input_normalization(feats)
        f = feats.reshape(-1, N_FEATURES).to(self.feat_lo)
        self.feat_lo.copy_(f.amin(0))
        self.feat_hi.copy_(f.amax(0))

    def raw(self, boundary: Boundary, W: Tensor, feats: Tensor | None = None,
            g_rel: Tensor | None = None) -> dict[str, Tensor]:
        """Network outputs with the prior added: ``c`` (..., 6, n_out), ``tau`` (...), ``T`` (...),
        ``feats`` (..., N_FEATURES), ``log_g`` (..., 6). ``feats``: precomputed :func:`features`;
        ``g_rel``: precomputed ``boundary.relative()``."""
        g_rel = boundary.relative() if g_rel is None else g_rel
        f = features(boundary, W, self.cfg.embed_delta, g_rel) if feats is None else feats
        wdtype = self.net.input_shift.dtype
        # the weights keep their own dtype (float32 shipped); outputs return to the problem's dtype
        c_net, tau_net = self.net(f.to(wdtype))
        c_net, tau_net = c_net.to(f.dtype), tau_net.to(f.dtype)
        log_g = f[..., 9:15]
        lim = self.cfg.limits
        if self.cfg.prior:
            # log_g[..., :3] is the rotation vector of g0^-1 gT: its angle need not be recomputed
            T_hint = lim.duration_hint(g_rel, angle=log_g[..., :3].norm(dim=-1)).expand(tau_net.shape)
            tau = inverse_softplus((T_hint - T_EPS).clamp_min(1e-3)) + tau_net
        else:
            tau = tau_net
        T = _duration(tau, T_EPS, lim.T_max)  # the network's output is not re-checked
        return {"c": self.cfg.c_scale * c_net, "tau": tau, "T": T, "feats": f, "log_g": log_g}

    def coefficients(self, c: Tensor, boundary: Boundary, T: Tensor, log_g: Tensor) -> Tensor:
        """All normalised coefficients (..., 6, n+1) from head output ``c`` (prior added here)."""
        s, n, variant = self.cfg.s, self.cfg.degree, self.cfg.variant
        if self.cfg.prior and variant == "hard":
            # completion is affine in c_f: reuse the prior's boundary part instead of completing again
            base, a_part = flat_free_and_part(boundary, T, s, n, log_g)
            return a_part + (base + c) @ homogeneous(n, s, c).T
        if self.cfg.prior:
            base = flat_free(boundary, T, s, n, log_g)
        else:
            base = T.new_zeros(T.shape + (6, n_free(n, s)))
        if variant == "hard":
            return complete_coefficients(base + c, boundary, T, s)
        full = complete_coefficients(base, boundary, T, s)
        if variant == "soft":
            return full + c
        nb = s - 1  # "start": the start data fixed, every other coefficient predicted
        start = torch.stack([T[..., None] ** k * boundary.derivative(k, "start").expand(T.shape + (6,))
                             / math.factorial(k) for k in range(nb)], -1)
        return torch.cat((start, full[..., nb:] + c), -1)

    def forward(self, boundary: Boundary, W: Tensor) -> tuple[TwistPolynomial, dict[str, Tensor]]:
        """Differentiable plan from I to ``g0^-1 gT``: (TwistPolynomial (...), raw outputs dict)."""
        out = self.raw(boundary, W)
        a = self.coefficients(out["c"], boundary, out["T"], out["log_g"])
        return TwistPolynomial.from_normalized(a, out["T"]), out

    # ------------------------------------------------------------------ inference and files

    def plan(self, boundary: Boundary, W: Tensor, refine: bool | str = False, return_info: bool = False, **kw):
        """Batched plans from I to ``g0^-1 gT``: a ``TwistPolynomial`` (or ``(poly, PlanInfo)``).

        See :func:`se3gym.generator.plan.plan` (``tol``, ``max_iter``, ``warn`` keywords). With
        ``return_info=True`` the :class:`~se3gym.generator.plan.PlanInfo` carries the raw and
        refined pose errors, the refinement iterations per problem, and the distribution flags.
        """
        from se3gym.generator.plan import plan

        return plan(self, boundary, W, refine=refine, return_info=return_info, **kw)

    def propose(self, boundary: Boundary, W: Tensor, refine: bool | str = False, **kw):
        """The network's free coefficients ``c`` and raw duration ``tau`` (optionally refined), as a
        :class:`~se3gym.generator.plan.Proposal`: ``.c``, ``.tau``, ``.T``, ``.info`` and
        ``.plan(dc, dtau)``, which with no residuals equals :meth:`plan` (same keywords)."""
        from se3gym.generator.plan import propose

        return propose(self, boundary, W, refine=refine, **kw)

    def distribution_flags(self, boundary: Boundary, W: Tensor) -> dict[str, Tensor]:
        """Masks of problems outside the training distribution (``features.distribution_flags``)."""
        return distribution_flags(self, boundary, W)

    def save(self, path, meta: dict | None = None):
        """Write a model-only checkpoint (``se3gym.generator.checkpoint``)."""
        return checkpoint.save(self, path, meta)

    @classmethod
    def load(cls, path) -> "Generator":
        """Load a checkpoint (model-only or training snapshot); ``ValueError``/``FileNotFoundError``
        naming what is wrong."""
        return cls.from_checkpoint(checkpoint.read(path), path)

    @classmethod
    def from_checkpoint(cls, obj: dict, path="<checkpoint>") -> "Generator":
        """A generator from a validated checkpoint dict (``checkpoint.read``), weights loaded and
        checked against the code, in eval mode, ``meta`` set."""
        try:
            cfg = GeneratorConfig.from_dict(obj["generator"])
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(f"generator checkpoint {path} has a config this code cannot build: {exc}") from exc
        return checkpoint.load_weights(cls(cfg), obj, path)

    @classmethod
    def pretrained(cls) -> "Generator":
        """The shipped generator ``assets/generator.pt`` (see ``assets/MODEL.md``)."""
        from se3gym.generator.pretrained import pretrained_path

        return cls.load(pretrained_path())
