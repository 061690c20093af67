"""Stage 2: quadrotor feasibility (paper, "Model Adaptation for Quadrotor Deployment").

From stage 1's checkpoint, on the same quadrotor problems, the loss is stage 1's (the generator's
augmented Lagrangian) plus

    sum_{i in align, rate, tilt, thrust, moment, rotor, align_rate, end_rate, end_attitude} mean(lambda_i c_i + rho_i / 2 c_i^2)
    + w_anchor mean(anchor(plan, plan_stage1)) + w_duration mean(((T - T_stage1) / T_stage1)^2)

with the quadrotor terms ``c_i`` of :mod:`finetune.penalties` (all ``>= 0``, so ``phi(c) = c`` as in
``se3gym.generator.losses``), their multipliers updated online by the same projected rule
(:class:`QuadMultipliers` reuses ``Multipliers.update``), and the anchor measured against the frozen
stage-1 generator's plan of the same problem (:func:`finetune.penalties.anchor`). The plans are in
planning units; the quadrotor terms are evaluated on their SI conversion
(``PlanningUnits.poly_from_planning``) from each problem's start attitude ``R0``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from finetune.data import QuadDataConfig, QuadProblems
from finetune.penalties import QUAD_TERMS, QuadLimits, alignment_angle, anchor, quad_state, quad_terms
from finetune.stage1 import FinetuneConfig, Objective, build_common, load_sections, quad_params, run_finetune
from se3gym.generator.losses import LossConfig, Multipliers
from se3gym.generator.model import Generator
from se3gym.geometry import se3


#: The terms added after the first shipped chains: off (0) unless a config sets them, so a config
#: written before them still trains what it did.
LATER_TERMS = ("rotor", "align_rate", "end_rate", "end_attitude")
#: Stage 2's constraint terms: the quadrotor terms of :mod:`finetune.penalties` and the terminal
#: attitude (:func:`end_attitude`).
STAGE2_TERMS = QUAD_TERMS + ("end_attitude",)


def _per_term(value: float, later: float = 0.0) -> dict:
    return {k: (later if k in LATER_TERMS else value) for k in STAGE2_TERMS}


@dataclass(frozen=True, kw_only=True)
class QuadPenaltyConfig:
    """Stage-2 terms: limits (relative to the vehicle's parameters), augmented-Lagrangian settings per
    quadrotor term, and the anchor.

    Attributes:
        omega_max: body-rate bound [rad/s]. tilt_max_deg: tilt bound [deg].
        thrust_min_weight: least collective thrust as a fraction of the weight [-].
        thrust_margin: largest collective thrust as a fraction of the four rotors' maximum [-].
        moment_margin: moment bounds as a fraction of the mixer's largest moments [-].
        rotor_margin: largest rotor thrust as a fraction of a rotor's maximum [-].
        points: collocation intervals M of the quadrotor terms.
        w_anchor: weight of the anchor term [-]; anchor_points: its sample intervals.
        w_duration: weight of ``((T - T_ref) / T_ref)^2`` beside the anchor [-] (T_ref the frozen
            reference's duration): holds the durations where the anchor's weak duration part lets the
            penalties buy feasibility with slower plans (0: off).
        anchor: checkpoint of the frozen reference (stage 1); "" uses the stage's ``init``.
        lambda0, rho, eta, lambda_max: dicts over :data:`STAGE2_TERMS` (the :data:`LATER_TERMS` default to 0,
            off; a config may give a part of a dict, the rest keeps the defaults).
    """

    omega_max: float = 3.0
    tilt_max_deg: float = 30.0
    thrust_min_weight: float = 0.3
    thrust_margin: float = 0.8
    moment_margin: float = 0.5
    rotor_margin: float = 0.9
    points: int = 32
    w_anchor: float = 1.0
    w_duration: float = 0.0
    anchor_points: int = 16
    anchor: str = ""
    lambda0: dict = field(default_factory=lambda: _per_term(100.0))
    rho: dict = field(default_factory=lambda: _per_term(100.0))
    eta: dict = field(default_factory=lambda: _per_term(10.0))
    lambda_max: dict = field(default_factory=lambda: _per_term(1.0e4, later=1.0e4))

    def __post_init__(self) -> None:
        for name in ("lambda0", "rho", "eta", "lambda_max"):
            d = getattr(self, name)
            if set(d) != set(STAGE2_TERMS) or not all(math.isfinite(float(v)) and float(v) >= 0 for v in d.values()):
                raise ValueError(f"{name} must map each of {STAGE2_TERMS} to a finite number >= 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, {k: float(v) for k, v in d.items()})
        if not (math.isfinite(self.rotor_margin) and 0 < self.rotor_margin <= 1):
            raise ValueError(f"rotor_margin must be a fraction in (0, 1] of a rotor's largest thrust, got {self.rotor_margin!r}")
        for name in ("w_anchor", "w_duration"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        for name in ("points", "anchor_points"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an int >= 1, got {getattr(self, name)!r}")

    def limits(self, params) -> QuadLimits:
        return QuadLimits.from_params(params, omega_max=self.omega_max, tilt_max_deg=self.tilt_max_deg,
                                      thrust_min_weight=self.thrust_min_weight, thrust_margin=self.thrust_margin,
                                      moment_margin=self.moment_margin, rotor_margin=self.rotor_margin)


class QuadMultipliers(Multipliers):
    """Online multipliers of the stage-2 terms: ``Multipliers`` with the keys :data:`STAGE2_TERMS`
    (a state saved before a term existed starts that term at its ``lambda0``)."""

    def __init__(self, cfg: QuadPenaltyConfig, values: dict | None = None):  # noqa: D107 (same update rule)
        self.cfg = cfg
        self.values = {k: float(cfg.lambda0[k]) for k in STAGE2_TERMS}
        if values:
            self.values.update({k: float(v) for k, v in values.items() if k in STAGE2_TERMS})


def stage2_terms(plan, batch: QuadProblems, limits: QuadLimits, units, points: int = 32,
                 n_steps: int = 16, end_attitude_on: bool = True) -> dict[str, torch.Tensor]:
    """Per-problem stage-2 terms (each (B,)) of planning-unit plans of ``batch`` (:data:`STAGE2_TERMS`),
    plus the mean alignment angle ``align_deg`` [deg] and the terminal attitude error
    ``end_attitude_deg`` [deg]."""
    st = quad_state(units.poly_from_planning(plan), batch.R0, limits, points)
    terms = quad_terms(st, limits)
    terms["align_deg"] = torch.rad2deg(alignment_angle(st)).mean(-1)
    terms["end_attitude"] = end_attitude(plan, batch.boundary(), n_steps, grad=end_attitude_on)
    terms["end_attitude_deg"] = torch.rad2deg(terms["end_attitude"].sqrt())
    return terms


def end_attitude(plan, boundary, n_steps: int = 16, grad: bool = True) -> torch.Tensor:
    """(B,) ``|log(R_T^-1 R_hat_T)|^2`` [rad^2]: the squared angle between the plan's terminal attitude
    (Magnus-4, ``n_steps`` steps) and the goal's.

    The generator's pose constraint measures the terminal pose in the metric ``W``, whose rotational
    block is ``J / (m ell^2)`` for a quadrotor (~5e-3 in the sprint units), so a raw plan can miss
    the goal's heading by tens of degrees at almost no cost. A flight refines every plan onto the
    exact pose, and turning the heading at the end turns the end velocity with it: the refinement
    then changes the translation, and the thrust alignment that stage 2 trained is lost. This term
    holds the terminal attitude in radians, independently of ``W``. ``grad=False``: measured only (no
    autograd graph: the term is off)."""
    if not grad:
        with torch.no_grad():
            return end_attitude(plan, boundary, n_steps)
    g_hat = plan.end_pose(n_steps)
    return se3.log(se3.inverse(boundary.relative()) @ g_hat, check=False)[..., :3].square().sum(-1)


class Stage2Objective(Objective):
    """Stage 2's loss (module docstring); ``ref`` is the frozen stage-1 generator."""

    def __init__(self, gen: Generator, loss: LossConfig, quad: QuadPenaltyConfig, ref: Generator, params=None,
                 units=None):
        super().__init__(gen, loss)
        from se3gym.envs.units import PlanningUnits

        self.quad, self.ref = quad, ref.eval()
        for p in self.ref.parameters():
            p.requires_grad_(False)
        self.limits = quad.limits(params or quad_params())
        self.units = PlanningUnits() if units is None else units  # the data's: its SI terms use the same units
        self.qmult = QuadMultipliers(quad)

    def __call__(self, plan, batch: QuadProblems, step: int):
        loss, means = super().__call__(plan, batch, step)
        q = self.quad
        on = any(v["end_attitude"] > 0 for v in (q.lambda0, q.rho, q.eta, self.qmult.values))  # else only measured
        terms = stage2_terms(plan, batch, self.limits, self.units, q.points, self.loss.n_steps, end_attitude_on=on)
        for k in STAGE2_TERMS:
            c = terms[k]
            loss = loss + (self.qmult.values[k] * c + 0.5 * q.rho[k] * c * c).mean()
        with torch.no_grad():
            ref_plan, _ = self.ref(batch.boundary(), batch.W)
        a = anchor(plan, ref_plan.detach(), batch.W, q.anchor_points)
        loss = loss + q.w_anchor * a.mean()
        dT = ((plan.T - ref_plan.T.detach()) / ref_plan.T.detach()).square()
        if q.w_duration > 0:
            loss = loss + q.w_duration * dT.mean()
        means["duration_change"] = float(dT.detach().sqrt().mean())
        means.update({k: float(v.detach().mean()) for k, v in terms.items()})
        means["anchor"] = float(a.detach().mean())
        means["loss"] = float(loss.detach())
        return loss, means

    def update(self, means: dict[str, float]) -> None:
        super().update(means)
        self.qmult.update({k: means[k] for k in STAGE2_TERMS})

    def state_dict(self) -> dict:
        return {**super().state_dict(), "quad": self.qmult.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        super().load_state_dict(d)
        self.qmult = QuadMultipliers(self.quad, d["quad"])


@dataclass(frozen=True, kw_only=True)
class Stage2Config:
    """A stage-2 run: ``[finetune]``, ``[loss]``, ``[data]`` as stage 1, plus ``[quad]``."""

    finetune: FinetuneConfig = field(default_factory=lambda: FinetuneConfig(
        init="assets/generator_quad_stage1.pt", out_dir="runs/finetune_stage2"))
    loss: LossConfig = field(default_factory=LossConfig)
    data: QuadDataConfig = field(default_factory=QuadDataConfig)
    quad: QuadPenaltyConfig = field(default_factory=QuadPenaltyConfig)


def load_stage2(path: str | Path) -> Stage2Config:
    """``assets/configs/finetune_stage2.toml``-style file -> :class:`Stage2Config`."""
    d = load_sections(path, {"finetune", "loss", "data", "quad"})
    fc, lc, dc = build_common(d, path)
    quad = dict(d.get("quad", {}))
    for k in ("lambda0", "rho", "eta", "lambda_max"):  # a partial dict overrides the defaults
        if k in quad:
            quad[k] = {**getattr(QuadPenaltyConfig(), k), **quad[k]}
    try:
        qc = QuadPenaltyConfig(**quad)
    except TypeError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    return Stage2Config(finetune=fc, loss=lc, data=dc, quad=qc)


def train_stage2(cfg: Stage2Config, resume: bool = True, log=print) -> tuple[dict, Generator]:
    """Run (or resume) stage 2; the anchor reference is ``quad.anchor`` or else ``finetune.init``."""
    ref_path = cfg.quad.anchor or cfg.finetune.init
    dtype = {"float32": torch.float32, "float64": torch.float64}[cfg.finetune.dtype]
    ref = Generator.load(ref_path).to(dtype)
    meta = {"anchor": str(ref_path), "quad": {k: getattr(cfg.quad, k) for k in cfg.quad.__dataclass_fields__}}
    return run_finetune(cfg.finetune, cfg.data, lambda gen: Stage2Objective(gen, cfg.loss, cfg.quad, ref, units=cfg.data.units),
                        stage="stage2", resume=resume, extra_meta=meta, log=log, resume_compat=_older_terms_off)


def _older_terms_off(have: dict, want: dict) -> None:
    """A snapshot written before a term of :data:`LATER_TERMS` existed ran without it: where this run
    has that term off (``lambda0 = rho = eta = 0``), its settings (``lambda_max`` too) match."""
    hq, wq = have.get("quad"), want.get("quad")
    if not isinstance(hq, dict) or not isinstance(wq, dict):
        return
    for term in LATER_TERMS:
        if all(isinstance(hq.get(k), dict) and term not in hq[k] for k in ("lambda0", "rho", "eta", "lambda_max")) \
                and all(wq.get(k, {}).get(term) == 0.0 for k in ("lambda0", "rho", "eta")):
            for k in ("lambda0", "rho", "eta", "lambda_max"):
                hq[k][term] = wq[k][term]


__all__ = ["QuadDataConfig", "QuadMultipliers", "QuadPenaltyConfig", "Stage2Config", "Stage2Objective",
           "load_stage2", "stage2_terms", "train_stage2"]
