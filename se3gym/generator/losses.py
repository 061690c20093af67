"""Training losses of the generator (paper, "Loss Functions") and the augmented Lagrangian.

Per problem, for a plan ``xi_hat`` of duration T under metric W (order s):

* ``energy``  ``J_s = int_0^T |nabla_V^{s-1} V|_W^2 dt`` (exact Gauss-Legendre);
* ``el``      ``1/M sum_k |E_s(t_k)|_W^2`` at ``t_k = k T / M``, k = 1..M (``el_points``);
* ``time``    ``T``;
* ``pose``    ``c_pose = |log(gT^-1 g_hat_T)|_W^2`` (Magnus-4 with ``n_steps`` steps);
* ``dyn``     ``c_dyn = Limits.violation``: mean over the M points of
  ``sum_i relu(|xi^(i)| / bound_i - 1)^2`` (angular and linear parts, i = 0..s-2, p = 2);
* ``bnd``     (variants ``soft``/``start`` only) boundary-data error
  ``sum_k sum_end |(xi^(k)(end) - target) / bound_k|^2`` (dimensionless).

Objective per problem ``o = w_energy J + alpha_t T``. With ``objective="log"`` (default) the batch
objective is ``J_hat = mean log(o) + w_el mean(el / sg(o))`` (``sg``: no gradient): the per-problem
optimum is unchanged, but problems whose energies differ by 1e4 (the flat guess under WB/WCB)
weigh alike; with ``"linear"`` it is ``mean(o + w_el el) / obj_scale`` (the paper's form). Then
``L = J_hat + sum_i (lambda_i c_i + rho_i / 2 c_i^2)`` for i in pose, dyn (, bnd) (every c_i >= 0,
so ``phi(c) = c``), with the multipliers updated online from the batch means,
``lambda_i <- clip(lambda_i + eta_i mean(c_i), 0, lambda_max_i)`` (:class:`Multipliers`).
Any term is switched off by a zero weight (``w_energy``, ``w_el``, ``alpha_t``) or ``use_pose`` /
``use_dyn`` (ablations). ``obj_scale`` only rescales: J + alpha_t T is a few hundred here.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from se3gym.problem import Limits
from se3gym.trajectory import Boundary, TwistPolynomial, pose_error

CONSTRAINTS = ("pose", "dyn", "bnd")


@dataclass(frozen=True, kw_only=True)
class LossConfig:
    """Weights and discretization of the training loss (see the module docstring).

    Attributes:
        w_energy: weight of J_s [-].
        objective: ``"log"`` or ``"linear"`` (module docstring).
        w_el: weight ``alpha_e`` of the mean squared EL residual [J units / E^2 units ~ s^(4s-2)].
        alpha_t: weight of the duration [energy units / s] (the reference optimizer's default 50).
        obj_scale: divides the objective [energy units].
        el_points: collocation points M of the EL residual (50..100 in the paper).
        el_batch: EL residual on the first ``el_batch`` problems of each batch only (0: all); the EL
            jets to order 5 cost 10x the rest of the loss on a CPU.
        el_every: EL residual on every ``el_every``-th training step only, weighted by ``el_every``
            there (same average weight; the jets' cost is per call, not per point, on a CPU).
        dyn_points: collocation points of the dynamic violation.
        n_steps: Magnus-4 steps of the terminal pose during training.
        use_pose, use_dyn: include the pose / dynamic constraint.
        lambda0, rho, eta, lambda_max: augmented-Lagrangian settings per constraint, as dicts
            ``{"pose": ..., "dyn": ..., "bnd": ...}``.
    """

    objective: str = "log"
    w_energy: float = 1.0
    w_el: float = 1.0e-5
    alpha_t: float = 50.0
    obj_scale: float = 100.0
    el_points: int = 50
    el_batch: int = 32
    el_every: int = 1
    dyn_points: int = 50
    n_steps: int = 16
    use_pose: bool = True
    use_dyn: bool = True
    lambda0: dict = dataclasses.field(default_factory=lambda: {"pose": 10.0, "dyn": 10.0, "bnd": 10.0})
    rho: dict = dataclasses.field(default_factory=lambda: {"pose": 10.0, "dyn": 10.0, "bnd": 10.0})
    eta: dict = dataclasses.field(default_factory=lambda: {"pose": 1.0, "dyn": 1.0, "bnd": 1.0})
    lambda_max: dict = dataclasses.field(default_factory=lambda: {"pose": 1.0e3, "dyn": 1.0e3, "bnd": 1.0e3})

    def __post_init__(self) -> None:
        if self.objective not in ("log", "linear"):
            raise ValueError(f"objective must be 'log' or 'linear', got {self.objective!r}")
        for name in ("w_energy", "w_el", "alpha_t"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not (math.isfinite(self.obj_scale) and self.obj_scale > 0):
            raise ValueError(f"obj_scale must be finite and > 0, got {self.obj_scale!r}")
        for name in ("el_points", "dyn_points", "n_steps", "el_every"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an int >= 1, got {getattr(self, name)!r}")
        if not isinstance(self.el_batch, int) or self.el_batch < 0:
            raise ValueError(f"el_batch must be an int >= 0, got {self.el_batch!r}")
        for name in ("lambda0", "rho", "eta", "lambda_max"):
            d = getattr(self, name)
            if set(d) != set(CONSTRAINTS) or not all(math.isfinite(float(v)) and float(v) >= 0 for v in d.values()):
                raise ValueError(f"{name} must map each of {CONSTRAINTS} to a finite number >= 0, got {d!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def boundary_error(plan: TwistPolynomial, boundary: Boundary, s: int, limits: Limits) -> Tensor:
    """(...) dimensionless boundary-data error of ``plan`` (zero for the hard variant)."""
    ends = torch.tensor([0.0, 1.0], dtype=plan.dtype, device=plan.device)
    total = plan.T.new_zeros(plan.shape)
    for k in range(s - 1):
        x = plan.twist(tau=ends, order=k)  # (..., 2, 6)
        b_w, b_v = limits.bounds(k)
        scale = torch.tensor([b_w] * 3 + [b_v] * 3, dtype=plan.dtype, device=plan.device)
        for i, end in enumerate(("start", "end")):
            d = (x[..., i, :] - boundary.derivative(k, end)) / scale
            total = total + d.square().sum(-1)
    return total


def loss_terms(plan: TwistPolynomial, boundary: Boundary, W: Tensor, cfg: LossConfig, limits: Limits,
               s: int = 3, variant: str = "hard", with_el: bool = True) -> dict[str, Tensor]:
    """Per-problem loss terms (each (B,)) of a batch of plans from I to ``boundary.relative()``.

    ``el`` covers only the first ``el_batch`` problems (shape (min(B, el_batch),)) when set, and is
    left out when ``with_el`` is false.
    """
    terms: dict[str, Tensor] = {"T": plan.T}
    if cfg.w_energy > 0:
        terms["energy"] = plan.energy(W, s)
    if cfg.w_el > 0 and with_el:
        nb = plan.shape[0] if cfg.el_batch == 0 else min(cfg.el_batch, plan.shape[0])
        tau = torch.arange(1, cfg.el_points + 1, dtype=plan.dtype, device=plan.device) / cfg.el_points
        E = plan[:nb].el_residual(W[:nb] if W.dim() == 3 else W, s, tau=tau)  # (nb, M, 6)
        Wn = W[:nb] if W.dim() == 3 else W
        terms["el"] = ((E @ Wn) * E).sum(-1).mean(-1)
    if cfg.use_pose:
        terms["pose"] = pose_error(plan.end_pose(cfg.n_steps), boundary.relative(), W)
    if cfg.use_dyn and s >= 2:
        tau = torch.arange(1, cfg.dyn_points + 1, dtype=plan.dtype, device=plan.device) / cfg.dyn_points
        terms["dyn"] = limits.violation([plan.twist(tau=tau, order=i) for i in range(min(s - 1, 2))])
    if variant != "hard" and s >= 2:
        terms["bnd"] = boundary_error(plan, boundary, s, limits)
    return terms


class Multipliers:
    """Online Lagrange multipliers ``lambda_i`` of the augmented Lagrangian (floats)."""

    def __init__(self, cfg: LossConfig, values: dict | None = None):
        self.cfg = cfg
        self.values = {k: float(cfg.lambda0[k]) for k in CONSTRAINTS}
        if values:
            self.values.update({k: float(v) for k, v in values.items()})

    def update(self, means: dict[str, float]) -> None:
        """``lambda <- clip(lambda + eta * mean(c), 0, lambda_max)`` for each constraint present."""
        for k, m in means.items():
            if k in self.values:
                lam = self.values[k] + self.cfg.eta[k] * float(m)
                self.values[k] = min(max(lam, 0.0), float(self.cfg.lambda_max[k]))

    def state_dict(self) -> dict:
        return dict(self.values)


def total_loss(terms: dict[str, Tensor], cfg: LossConfig, mult: Multipliers,
               el_factor: float = 1.0) -> tuple[Tensor, dict[str, float]]:
    """Scalar augmented Lagrangian of the batch and the batch means of every term (floats).

    ``el_factor`` multiplies ``w_el`` (``el_every`` on the steps that carry the EL term).
    """
    o = cfg.alpha_t * terms["T"]
    if "energy" in terms:
        o = o + cfg.w_energy * terms["energy"]
    if cfg.objective == "log":
        loss = torch.log(o.clamp_min(1e-12)).mean()
        if "el" in terms:
            n = terms["el"].shape[0]
            loss = loss + el_factor * cfg.w_el * (terms["el"] / o[:n].detach().clamp_min(1e-12)).mean()
    else:
        loss = o.mean() / cfg.obj_scale
        if "el" in terms:
            loss = loss + el_factor * cfg.w_el * terms["el"].mean() / cfg.obj_scale
    for k in CONSTRAINTS:
        if k in terms:
            c = terms[k]
            loss = loss + (mult.values[k] * c + 0.5 * cfg.rho[k] * c * c).mean()
    means = {k: float(v.detach().mean()) for k, v in terms.items()}
    means["objective"] = means.get("energy", 0.0) + cfg.alpha_t * means["T"]  # J + alpha_t T, as the reference
    means["loss"] = float(loss.detach())
    return loss, means
