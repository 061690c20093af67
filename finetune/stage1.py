"""Fine-tuning loop (both stages) and stage 1: adapt the pretrained generator to quadrotor problems.

Stage 1 starts from a generator checkpoint (``init``) and minimises the generator's own training
loss (``se3gym.generator.losses``: objective, EL residual, augmented-Lagrangian pose and dynamic
terms, with its :class:`~se3gym.generator.losses.Multipliers`) on fresh draws from
:func:`finetune.data.sample_quad_problems` under ``W_quad`` (planning units). The loop,
:func:`run_finetune`, is shared with stage 2, which adds its terms through an :class:`Objective`.

The optimisation loop is the one pretraining uses (:mod:`se3gym.generator.loop`: schedule, atomic
snapshots ``out_dir/last.pt`` with optimizer, multipliers and step, resume, CSV log, stops); this
module brings its data source and objective as the loop's hooks, the validation ``evaluate`` of
``se3gym.generator.train``, and a model-only export with ``meta`` at the end.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import torch

from finetune.data import QuadDataConfig, QuadProblems, sample_quad_problems
from se3gym.envs.units import PlanningUnits
from se3gym.generator import checkpoint as ckpt
from se3gym.generator.losses import LossConfig, Multipliers, loss_terms, total_loss
from se3gym.generator.model import Generator
from se3gym.generator import loop
from se3gym.generator.train import LoopConfig, evaluate, lr_at


@dataclass(frozen=True, kw_only=True)
class FinetuneConfig(LoopConfig):
    """Schedule and bookkeeping of a fine-tuning stage: the
    :class:`~se3gym.generator.train.LoopConfig` fields (with the defaults below) and

    Attributes:
        init: checkpoint the stage starts from (stage 1: the pretrained model; stage 2: stage 1's).
        n_val: validation problems.
    """

    init: str = "assets/generator.pt"
    n_val: int = 96
    steps: int = 400
    batch: int = 128
    lr: float = 1.0e-4
    lr_min: float = 1.0e-6
    warmup: int = 20
    checkpoint_every_s: float = 120.0
    out_dir: str = "runs/finetune_stage1"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.n_val, int) or self.n_val < 1:
            raise ValueError(f"n_val must be an int >= 1, got {self.n_val!r}")


class Objective:
    """Stage 1's loss: the generator's augmented Lagrangian (``loss_terms`` + ``total_loss``)."""

    def __init__(self, gen: Generator, loss: LossConfig):
        self.gen, self.loss = gen, loss
        self.mult = Multipliers(loss)

    def __call__(self, plan, batch: QuadProblems, step: int) -> tuple[torch.Tensor, dict[str, float]]:
        """Scalar loss and batch means of every term of ``plan`` (the generator's output on ``batch``)."""
        cfg, lc = self.gen.cfg, self.loss
        bd = batch.boundary()
        terms = loss_terms(plan, bd, batch.W, lc, cfg.limits, cfg.s, cfg.variant, with_el=step % lc.el_every == 0)
        return total_loss(terms, lc, self.mult, el_factor=float(lc.el_every))

    def update(self, means: dict[str, float]) -> None:
        self.mult.update({k: means[k] for k in ("pose", "dyn", "bnd") if k in means})

    def state_dict(self) -> dict:
        return {"base": self.mult.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.mult = Multipliers(self.loss, d["base"])


def _dtype(name: str) -> torch.dtype:
    return {"float32": torch.float32, "float64": torch.float64}[name]


def quad_params():
    """Parameters of the shipped Crazyflie model (``quad_sim.Quadrotor.crazyflie().params``)."""
    import quad_sim

    return quad_sim.Quadrotor.crazyflie().params


def run_finetune(fc: FinetuneConfig, data: QuadDataConfig, make_objective, *, stage: str,
                 resume: bool = True, extra_meta: dict | None = None, log=print,
                 resume_compat=None) -> tuple[dict, Generator]:
    """Fine-tune from ``fc.init`` (module docstring); returns (last metrics, the generator).

    Args:
        make_objective: ``gen -> Objective`` (stage 1: :class:`Objective`).
        resume_compat: ``(snapshot meta, this run's meta) -> None``, fills in what a snapshot older than
            a setting lacks (``se3gym.generator.loop.resume_state``).
        stage: "stage1" | "stage2", written into the checkpoint meta.
    """
    dtype = _dtype(fc.dtype)  # (thread policy is the caller's: the command sets fc.threads)
    out = Path(fc.out_dir)
    last = out / "last.pt"
    gen = Generator.load(fc.init).to(dtype)
    init_meta = dict(getattr(gen, "meta", {}))
    gen.train()
    obj = make_objective(gen)
    params = quad_params()
    val = sample_quad_problems(fc.n_val, params, data, seed=10_000_019 + fc.seed, dtype=dtype,
                               gen_limits=gen.cfg.limits)
    opt = torch.optim.AdamW(gen.parameters(), lr=fc.lr, weight_decay=fc.weight_decay)
    meta = {"stage": stage, "init": str(fc.init), "init_meta_data": init_meta.get("data", {}),
            "finetune": dataclasses.asdict(fc), "quad_data": _data_dict(data), "loss": obj.loss.to_dict(),
            **(extra_meta or {})}
    step0, elapsed0, metrics = 0, 0.0, {}
    if resume and last.exists():
        step0, elapsed0, metrics, mult_state = loop.resume_state(last, gen, opt, dtype, expect=meta,
                                                                 compat=resume_compat)
        obj.load_state_dict(mult_state)
        log(f"resumed from {last} at step {step0}")

    def batch_loss(step: int):
        batch = sample_quad_problems(fc.batch, params, data, seed=fc.seed * 1_000_003 + step, dtype=dtype,
                                     gen_limits=gen.cfg.limits)
        plan, _ = gen(batch.boundary(), batch.W)
        return obj(plan, batch, step)

    def measure(step: int, elapsed: float, gnorm: float, means: dict) -> dict:
        gen.eval()
        with torch.no_grad():
            vplan, _ = gen(val.boundary(), val.W)
            _, vmeans = obj(vplan, val, 1)
        row = {"step": step, "elapsed_s": round(elapsed, 1), "lr": lr_at(fc, step - 1), "grad_norm": gnorm,
               **{f"train_{k}": v for k, v in means.items()},
               **{f"val_{k}": v for k, v in vmeans.items() if k not in ("loss",)},
               "val_loss": vmeans["loss"], **evaluate(gen, val.problems)}
        gen.train()
        return row

    hooks = loop.Hooks(batch_loss=batch_loss, after_step=lambda step, means: obj.update(means), measure=measure,
                       extra_state=obj.state_dict, log_key=lambda k: not k.startswith("train_") or k == "train_loss")
    metrics, step, elapsed = loop.run(gen, gen, opt, fc, hooks, meta=meta, desc=f"se3gym finetune {stage}",
                                      step0=step0, elapsed0=elapsed0, metrics=metrics, log=log)
    gen.eval()
    if fc.export and step >= fc.steps:
        ckpt.save(gen, fc.export, {**meta, "metrics": metrics, "step": step, "elapsed_s": elapsed})
        log(f"exported {fc.export}")
    return metrics, gen


def _data_dict(data: QuadDataConfig) -> dict:
    d = dataclasses.asdict(data)
    d["units"] = {"length": data.units.length, "time": data.units.time}
    d["phases"] = list(data.phases)
    d["T_range"] = list(data.T_range)
    return d


@dataclass(frozen=True, kw_only=True)
class Stage1Config:
    """A stage-1 run: ``[finetune]``, ``[loss]`` (generator ``LossConfig``), ``[data]`` (``QuadDataConfig``)."""

    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: QuadDataConfig = field(default_factory=QuadDataConfig)


def load_sections(path: str | Path, allowed: set[str]) -> dict:
    """A TOML config as a dict (``FileNotFoundError`` / ``ValueError`` naming the file)."""
    import tomllib

    from se3gym.paths import resolve

    path = resolve(path)  # "assets/configs/..." finds the shipped config from any folder
    if not path.exists():
        raise FileNotFoundError(f"fine-tuning config not found: {path}")
    with open(path, "rb") as f:
        try:
            d = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path} is not valid TOML: {exc}") from exc
    unknown = set(d) - allowed
    if unknown:
        raise ValueError(f"{path}: unknown config sections {sorted(unknown)} (allowed: {sorted(allowed)})")
    return d


def build_common(d: dict, path) -> tuple[FinetuneConfig, LossConfig, QuadDataConfig]:
    """The ``[finetune]``, ``[loss]`` and ``[data]`` sections as dataclasses."""
    loss_d = dict(d.get("loss", {}))
    for k in ("lambda0", "rho", "eta", "lambda_max"):
        if k in loss_d:
            loss_d[k] = {**getattr(LossConfig(), k), **loss_d[k]}
    data_d = dict(d.get("data", {}))
    if "units" in data_d:
        data_d["units"] = PlanningUnits(**data_d["units"])
    for k in ("T_range", "phases"):
        if k in data_d:
            data_d[k] = tuple(data_d[k])
    try:
        return FinetuneConfig(**d.get("finetune", {})), LossConfig(**loss_d), QuadDataConfig(**data_d)
    except TypeError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def load_stage1(path: str | Path) -> Stage1Config:
    """``assets/configs/finetune_stage1.toml``-style file -> :class:`Stage1Config`."""
    fc, lc, dc = build_common(load_sections(path, {"finetune", "loss", "data"}), path)
    return Stage1Config(finetune=fc, loss=lc, data=dc)


def train_stage1(cfg: Stage1Config, resume: bool = True, log=print) -> tuple[dict, Generator]:
    """Run (or resume) stage 1."""
    return run_finetune(cfg.finetune, cfg.data, lambda gen: Objective(gen, cfg.loss), stage="stage1",
                        resume=resume, log=log)
