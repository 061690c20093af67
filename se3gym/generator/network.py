"""The metric-conditioned trajectory network of the paper ("Metric-Conditioned Trajectory Learning",
"Implementation Details"): boundary data and a metric embedding in, free coefficients ``c_f`` and a raw
duration ``tau`` out.

How we read the paper's architecture (it gives names, not equations, for some parts):

* **Inputs** (all relative to the start pose, by left invariance): the relative pose ``g0^-1 gT`` as the
  continuous 6D rotation representation (first two columns of R) plus the translation, its logarithm
  (6 numbers, which makes "how far" explicit), the boundary twists and twist derivatives
  ``xi0, xiT, dxi0, dxiT`` (24 numbers) and the 21-number Cholesky embedding of the metric.
  Inputs are standardized by a fixed affine map stored in the state dict (``input_shift/scale``).
* **Metric encoder** ``z = Phi_m(u)``: an MLP from the 21 numbers to a latent of size ``metric_dim``.
* **Boundary attention**: each boundary quantity (relative pose, its log, the four boundary vectors,
  the metric) becomes a token; the trunk's input embedding queries these tokens with multi-head
  cross-attention (in a narrower space of size ``attn_dim``, projected back to the trunk width:
  attention at the full width 384 cost five times the trunk on this CPU) and the result is added to it. It lets the network weigh, per problem, which end's
  motion dominates.
* **Trunk**: ``depth`` blocks of width ``width``, each ``h_i = act(N_i(Psi_i(h_{i-1}; z)) + h_{i-1})``:
  ``Psi_i`` is a linear layer modulated by the metric — **FiLM** (``gamma(z) * (A h) + beta(z)``) or
  **low-rank** adaptation (``A h + U diag(s(z)) V^T h + b(z)``, rank ``rank``) — ``N_i`` is LayerNorm,
  and the residual ``r_i`` is the identity.
* **Post-trunk residual refinement**: one more pre-norm residual MLP block on the trunk's output.
* **Heads**: ``c_f`` (``6 x n_out`` numbers, in normalized time ``tau = t/T``) and the raw duration
  ``tau``; their last layers start small so an untrained network proposes gentle trajectories.
  :class:`se3gym.generator.Generator` adds them to a closed-form prior (the flat guess and the
  duration hint, :mod:`se3gym.generator.prior`), so the heads learn corrections.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from se3gym._checks import check_tensor

#: Number of input features: 6D rotation + translation (9), log of relative pose (6),
#: four boundary vectors (24), metric embedding (21).
N_FEATURES = 9 + 6 + 24 + 21
#: Token slices of the feature vector used by boundary attention: (start, stop) per token.
TOKENS = ((0, 9), (9, 15), (15, 21), (21, 27), (27, 33), (33, 39), (39, 60))


@dataclass(frozen=True, kw_only=True)
class NetworkConfig:
    """Architecture of :class:`TrajectoryNet`.

    Attributes:
        n_out: number of predicted coefficient vectors (each 6 numbers) — ``n + 1 - 2(s - 1)`` for the
            hard-constrained model, fewer or more for the ablation variants.
        width: trunk width (paper: 384).
        depth: number of trunk blocks (paper: 4).
        cond: metric conditioning, ``"film"`` or ``"lowrank"``.
        rank: rank of the low-rank adaptation.
        metric_dim: size of the metric latent ``z``.
        attention: use boundary attention.
        heads: attention heads.
        attn_dim: width of the attention space (queries, keys, values).
        refine_block: use the post-trunk residual refinement block.
    """

    n_out: int
    width: int = 384
    depth: int = 4
    cond: str = "film"
    rank: int = 8
    metric_dim: int = 64
    attention: bool = True
    heads: int = 4
    attn_dim: int = 64
    refine_block: bool = True

    def __post_init__(self) -> None:
        if self.cond not in ("film", "lowrank"):
            raise ValueError(f"cond must be 'film' or 'lowrank', got {self.cond!r}")
        for name in ("n_out", "width", "depth", "rank", "metric_dim", "heads", "attn_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.attn_dim % self.heads:
            raise ValueError(f"attn_dim ({self.attn_dim}) must be divisible by heads ({self.heads})")

    def to_dict(self) -> dict:
        return asdict(self)


def _lin(m: nn.Linear, x: Tensor) -> Tensor:
    """``m(x)`` without the module call's overhead (a few us, which add up in a single plan)."""
    return nn.functional.linear(x, m.weight, m.bias)


def _norm(m: nn.LayerNorm, x: Tensor) -> Tensor:
    """``m(x)`` for a LayerNorm, without the module call."""
    return nn.functional.layer_norm(x, m.normalized_shape, m.weight, m.bias, m.eps)


class _FiLMBlock(nn.Module):
    """``act(LayerNorm(gamma(z) * (A h) + beta(z)) + h)``."""

    def __init__(self, width: int, metric_dim: int):
        super().__init__()
        self.lin = nn.Linear(width, width)
        self.film = nn.Linear(metric_dim, 2 * width)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)  # gamma = 1 + 0, beta = 0 at start
        self.norm = nn.LayerNorm(width)

    def forward(self, h: Tensor, z: Tensor) -> Tensor:
        return self.modulated(h, self.film(z))

    def modulated(self, h: Tensor, film: Tensor) -> Tensor:
        """The block with its FiLM output ``film = self.film(z)`` (..., 2 width) given."""
        gamma, beta = film.chunk(2, dim=-1)
        return nn.functional.silu(_norm(self.norm, torch.addcmul(beta, 1.0 + gamma, _lin(self.lin, h))) + h)


class _LowRankBlock(nn.Module):
    """``act(LayerNorm(A h + U diag(s(z)) V^T h + b(z)) + h)``."""

    def __init__(self, width: int, metric_dim: int, rank: int):
        super().__init__()
        self.lin = nn.Linear(width, width)
        self.U = nn.Parameter(torch.randn(width, rank) / width**0.5)
        self.V = nn.Parameter(torch.randn(width, rank) / width**0.5)
        self.scale = nn.Linear(metric_dim, rank)
        self.shift = nn.Linear(metric_dim, width)
        for m in (self.scale, self.shift):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)
        self.norm = nn.LayerNorm(width)

    def forward(self, h: Tensor, z: Tensor) -> Tensor:
        low = ((h @ self.V) * self.scale(z)) @ self.U.T
        return nn.functional.silu(self.norm(self.lin(h) + low + self.shift(z)) + h)


class TrajectoryNet(nn.Module):
    """Maps standardized features ``(..., N_FEATURES)`` to ``(c_f (..., 6, n_out), tau (...,))``."""

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.register_buffer("input_shift", torch.zeros(N_FEATURES))
        self.register_buffer("input_scale", torch.ones(N_FEATURES))
        self.metric_enc = nn.Sequential(
            nn.Linear(21, cfg.metric_dim), nn.SiLU(), nn.Linear(cfg.metric_dim, cfg.metric_dim)
        )
        self.inp = nn.Linear(N_FEATURES, w)
        if cfg.attention:
            d = cfg.attn_dim
            self.token_proj = nn.ModuleList([nn.Linear(b - a, d) for a, b in TOKENS])
            self.token_pos = nn.Parameter(torch.zeros(len(TOKENS), d))
            self.query = nn.Linear(w, d)
            self.attn = nn.MultiheadAttention(d, cfg.heads, batch_first=True)
            self.attn_out = nn.Linear(d, w)
            self.attn_norm = nn.LayerNorm(w)
        if cfg.cond == "film":
            self.blocks = nn.ModuleList([_FiLMBlock(w, cfg.metric_dim) for _ in range(cfg.depth)])
        else:
            self.blocks = nn.ModuleList([_LowRankBlock(w, cfg.metric_dim, cfg.rank) for _ in range(cfg.depth)])
        if cfg.refine_block:
            self.refine = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self._fused_cache: dict = {}  # inference copies of concatenated parameters (see _fused)
        self.head_c = nn.Linear(w, 6 * cfg.n_out)
        self.head_tau = nn.Linear(w, 1)
        nn.init.normal_(self.head_c.weight, std=1e-3)
        nn.init.zeros_(self.head_c.bias)
        nn.init.normal_(self.head_tau.weight, std=1e-3)
        nn.init.constant_(self.head_tau.bias, 1.5)  # softplus(1.5) + 0.01 ~ 1.7 s at start

    def set_input_normalization(self, features: Tensor) -> None:
        """Set the input standardization from a sample of raw features ``(N, N_FEATURES)``."""
        check_tensor(features, "features", (N_FEATURES,))
        f = features.reshape(-1, N_FEATURES).to(self.input_shift)
        self.input_shift.copy_(f.mean(0))
        self.input_scale.copy_(f.std(0).clamp_min(1e-3))

    def _fused(self, name: str, parts: list[Tensor], build) -> Tensor:
        """``build(parts)`` (a concatenation of parameters), cached for inference: rebuilt while
        autograd records (gradients must flow to the parts) or when a part changed in place."""
        if torch.is_grad_enabled():
            return build(parts)
        key = tuple((id(p), p.data_ptr(), p._version, p.dtype) for p in parts)
        hit = self._fused_cache.get(name)
        if hit is None or hit[0] != key:
            hit = (key, build(parts))
            self._fused_cache[name] = hit
        return hit[1]

    def _attend(self, h: Tensor, x: Tensor) -> Tensor:
        """Boundary attention of one query per problem, (B, width) -> (B, width): the
        ``nn.MultiheadAttention`` of ``self.attn`` written out (its parameters, no dropout), with the
        token projections as one block-diagonal layer; the same map in far fewer operations."""
        d, nh = self.cfg.attn_dim, self.cfg.heads
        F = nn.functional
        w_tok = self._fused("w_tok", [p.weight for p in self.token_proj], lambda w: torch.block_diag(*w))
        b_tok = self._fused("b_tok", [p.bias for p in self.token_proj], torch.cat)  # (n_tok d, N_FEATURES), (n_tok d,)
        tokens = F.linear(x, w_tok, b_tok).unflatten(-1, (len(TOKENS), d)) + self.token_pos  # (B, n_tok, d)
        w_in, b_in = self.attn.in_proj_weight, self.attn.in_proj_bias
        q = F.linear(_lin(self.query, h), w_in[:d], b_in[:d]).unflatten(-1, (nh, d // nh))  # (B, nh, dh)
        k, v = F.linear(tokens, w_in[d:], b_in[d:]).unflatten(-1, (2, nh, d // nh)).unbind(-3)  # (B, n_tok, nh, dh)
        p = torch.softmax(torch.einsum("bhe,bthe->bht", q, k) * (d // nh) ** -0.5, dim=-1)
        att = torch.einsum("bht,bthe->bhe", p, v).flatten(-2)
        att = _lin(self.attn.out_proj, att)
        return _norm(self.attn_norm, h + _lin(self.attn_out, att))

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        batch = features.shape[:-1]
        x = ((features - self.input_shift) / self.input_scale).reshape(-1, N_FEATURES)
        enc = self.metric_enc
        z = _lin(enc[2], nn.functional.silu(_lin(enc[0], x[:, 39:60])))
        h = _lin(self.inp, x)
        if self.cfg.attention:
            h = self._attend(h, x)
        if self.cfg.cond == "film":  # every block's FiLM from one layer
            w = self._fused("w_film", [blk.film.weight for blk in self.blocks], torch.cat)
            b = self._fused("b_film", [blk.film.bias for blk in self.blocks], torch.cat)
            films = nn.functional.linear(z, w, b)
            for blk, film in zip(self.blocks, films.chunk(len(self.blocks), dim=-1)):
                h = blk.modulated(h, film)
        else:
            for blk in self.blocks:
                h = blk(h, z)
        if self.cfg.refine_block:
            ref = self.refine
            h = h + _lin(ref[3], nn.functional.silu(_lin(ref[1], _norm(ref[0], h))))
        c_f = _lin(self.head_c, h).reshape(*batch, 6, self.cfg.n_out)
        tau = _lin(self.head_tau, h).reshape(batch)
        return c_f, tau
