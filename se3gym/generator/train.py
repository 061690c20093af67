"""Curriculum training of the generator (paper, "Implementation Details", "Dataset Generation").

Data: every step draws fresh problems from the sampler (:func:`se3gym.generator.data.sample_problems`,
the distribution of the stored splits), seeded by ``(seed, step, rank)``, so a resumed run sees the
same batches. Curriculum: two-dimensional over metric families ``W0 < WH < WB < WC < WCB`` and
motion phases ``RR < RM < MM``; stage ``(f, p, fraction)`` trains on the first f families x first p
phases (the batch split evenly over those cells) for ``fraction`` of the steps.

Each step: forward, :func:`losses.loss_terms`, augmented Lagrangian, AdamW step (warmup + cosine
learning rate), multiplier update from the batch means (all-reduced under DDP). Every
``eval_every`` steps a fixed validation draw (all cells) is measured; a CSV row is appended per
logged step; a snapshot (model + optimizer + multipliers + step) is written atomically every
``checkpoint_every_s`` seconds and at the end, and ``resume`` continues from it.

Data-parallel: launched by ``torchrun --nproc_per_node K``, each rank draws its own ``batch / K``
problems, gradients are averaged by DDP (gloo on the CPU); rank 0 writes logs and checkpoints.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist

from se3gym.generator import checkpoint as ckpt, loop
from se3gym.generator.loop import lr_at  # noqa: F401  (the schedule, also imported from here)
from se3gym.generator.data import FAMILIES, PHASES, DataConfig, ProblemSet, sample_problems, split
from se3gym.generator.losses import LossConfig, Multipliers, loss_terms, total_loss
from se3gym.generator.model import Generator, GeneratorConfig, features

DEFAULT_CURRICULUM = ((1, 1, 0.06), (2, 1, 0.06), (2, 2, 0.08), (3, 2, 0.1), (4, 2, 0.1), (4, 3, 0.1),
                      (5, 3, 0.5))


@dataclass(frozen=True, kw_only=True)
class LoopConfig:
    """Schedule and bookkeeping every training loop here shares: the generator's pretraining
    (:class:`TrainConfig`) and the quadrotor fine-tuning stages (``finetune.stage1.FinetuneConfig``).

    Attributes:
        steps: optimizer steps.
        batch: problems per step (all ranks together).
        lr, lr_min: peak and final learning rate (cosine after ``warmup`` steps), >= 0.
        warmup: linear warm-up steps.
        weight_decay, grad_clip: AdamW decay and gradient-norm clip.
        seed: data (and initialization) seed.
        eval_every: steps between validation measurements (and CSV rows).
        checkpoint_every_s: seconds between snapshots [s].
        out_dir: folder of ``last.pt`` and ``log.csv``.
        export: where the model-only checkpoint goes at the end ("" for none).
        threads: torch threads per process.
        max_minutes: stop (with a snapshot and export) after this much wall-clock time [min].
        stop_after: stop (with a snapshot) after this many steps of this invocation (0: never).
        progress: show a tqdm bar.
        dtype: ``"float32"`` (or ``"float64"``).
    """

    steps: int = 2000
    batch: int = 512
    lr: float = 1.0e-3
    lr_min: float = 2.0e-5
    warmup: int = 50
    weight_decay: float = 1.0e-5
    grad_clip: float = 1.0
    seed: int = 0
    eval_every: int = 50
    checkpoint_every_s: float = 180.0
    out_dir: str = "runs/pretrain"
    export: str = ""
    threads: int = 2
    max_minutes: float = 1.0e9
    stop_after: int = 0
    progress: bool = True
    dtype: str = "float32"

    def __post_init__(self) -> None:
        for name, low in (("steps", 1), ("batch", 1), ("eval_every", 1), ("threads", 1), ("warmup", 0),
                          ("stop_after", 0), ("seed", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise ValueError(f"{name} must be an int >= {low}, got {v!r}")
        for name, positive in (("lr", False), ("lr_min", False), ("weight_decay", False), ("grad_clip", True),
                               ("checkpoint_every_s", True), ("max_minutes", True)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v)
                    and (v > 0 if positive else v >= 0)):
                raise ValueError(f"{name} must be a number {'> 0' if positive else '>= 0'}, got {v!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")


@dataclass(frozen=True, kw_only=True)
class TrainConfig(LoopConfig):
    """Training schedule and bookkeeping of the pretraining: the :class:`LoopConfig` fields (batch:
    paper 512) and

    Attributes:
        curriculum: stages ``(n_families, n_phases, fraction of steps)``; fractions sum to 1.
        eval_per_cell: validation problems per (family, phase).
        stats_problems: problems (all cells) behind the input standardization and the training
            range of the distribution check.
        init: a generator checkpoint to start from ("" for a fresh network): its weights, input
            standardization and training range, and its final augmented-Lagrangian multipliers
            (``meta["metrics"]["lambda_*"]``) — continued training of a pretrained model on a new
            schedule. Its config must equal ``[generator]``.
        family_weights: relative share of the training batch per metric family (``{"WB": 3.0}``; a
            family not named weighs 1), split over the unlocked cells in proportion (largest
            remainders; equal weights give the even split). Validation stays even.
    """

    curriculum: tuple = DEFAULT_CURRICULUM
    eval_per_cell: int = 16
    stats_problems: int = 4096
    init: str = ""
    family_weights: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        cur = tuple(tuple(c) for c in self.curriculum)
        object.__setattr__(self, "curriculum", cur)
        for f, p, frac in cur:
            if not (1 <= int(f) <= len(FAMILIES) and 1 <= int(p) <= len(PHASES) and frac > 0):
                raise ValueError(f"curriculum stage {(f, p, frac)} needs 1 <= families <= {len(FAMILIES)}, "
                                 f"1 <= phases <= {len(PHASES)}, fraction > 0")
        if abs(sum(c[2] for c in cur) - 1.0) > 1e-6:
            raise ValueError(f"curriculum fractions must sum to 1, got {sum(c[2] for c in cur)}")
        for name in ("eval_per_cell", "stats_problems"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an int >= 1, got {getattr(self, name)!r}")
        fw = dict(self.family_weights)
        for fam, w in fw.items():
            if fam not in FAMILIES:
                raise ValueError(f"family_weights: unknown family {fam!r}; known: {', '.join(FAMILIES)}")
            if not (isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w >= 0):
                raise ValueError(f"family_weights[{fam!r}] must be a finite number >= 0, got {w!r}")
        object.__setattr__(self, "family_weights", {f: float(fw[f]) for f in FAMILIES if f in fw})
        for f, _, _ in cur:  # every stage's unlocked families must get some of the batch
            if sum(self.family_weights.get(fam, 1.0) for fam in FAMILIES[:int(f)]) <= 0:
                raise ValueError(f"family_weights give the families {', '.join(FAMILIES[:int(f)])} of a curriculum "
                                 "stage no share of the batch (weights sum to 0)")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["curriculum"] = [list(c) for c in self.curriculum]
        return d


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    """Everything a training run needs (one TOML file: [generator], [loss], [train], [data])."""

    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        unknown = set(d) - {"generator", "loss", "train", "data"}
        if unknown:
            raise ValueError(f"unknown config sections {sorted(unknown)}")
        gen = GeneratorConfig.from_dict({"network": {}, **d.get("generator", {})})
        loss_d = dict(d.get("loss", {}))
        for k in ("lambda0", "rho", "eta", "lambda_max"):
            if k in loss_d:
                loss_d[k] = {**getattr(LossConfig(), k), **loss_d[k]}
        data = DataConfig.from_dict({**DataConfig().as_dict(), **d.get("data", {})})
        return cls(generator=gen, loss=LossConfig(**loss_d), train=TrainConfig(**d.get("train", {})), data=data)

    @classmethod
    def from_toml(cls, path: str | Path) -> "RunConfig":
        import tomllib

        from se3gym.paths import resolve

        path = resolve(path)  # "assets/configs/..." finds the shipped config from any folder
        if not path.exists():
            raise FileNotFoundError(f"training config not found: {path}")
        with open(path, "rb") as f:
            try:
                d = tomllib.load(f)
            except tomllib.TOMLDecodeError as exc:
                raise ValueError(f"{path} is not valid TOML: {exc}") from exc
        try:
            return cls.from_dict(d)
        except TypeError as exc:
            raise ValueError(f"{path}: {exc}") from exc

    def to_dict(self) -> dict:
        return {"generator": self.generator.to_dict(), "loss": self.loss.to_dict(),
                "train": self.train.to_dict(), "data": self.data.as_dict()}


def data_version(cfg: DataConfig, dtype: str) -> dict:
    """What the training data was: sampler format version and config fingerprint."""
    from se3gym.generator import data_io

    return {"format": data_io.FORMAT, "version": data_io.VERSION,
            "fingerprint": data_io.config_fingerprint(cfg, dtype), "source": "sampler, fresh each step"}


def _seed(*parts: int) -> int:
    h = hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def stage_at(cfg: TrainConfig, step: int) -> tuple[int, int]:
    """(n_families, n_phases) of the curriculum stage of ``step`` (0-based)."""
    edge = 0.0
    for f, p, frac in cfg.curriculum:
        edge += frac * cfg.steps
        if step < edge:
            return int(f), int(p)
    return int(cfg.curriculum[-1][0]), int(cfg.curriculum[-1][1])


def draw(cells: list[tuple[str, str]], n: int, data: DataConfig, seed: int, dtype: torch.dtype,
         family_weights: dict | None = None) -> ProblemSet:
    """``n`` problems split over ``cells`` (evenly, or by ``family_weights``: :func:`split`), seeded."""
    sets = []
    fw = family_weights or {}
    for (fam, ph), k in zip(cells, split(n, [fw.get(f, 1.0) for f, _ in cells])):
        if k:
            g = torch.Generator().manual_seed(_seed(seed, fam, ph))
            sets.append(sample_problems(fam, ph, k, data, g, dtype))
    return ProblemSet.cat(sets)


@torch.no_grad()
def evaluate(gen: Generator, ps: ProblemSet, n_steps: int = 64) -> dict[str, float]:
    """Mean raw pose error, dynamic violation, objective J + 50 T, T and finiteness on ``ps``."""
    from se3gym.trajectory import pose_error

    bd = ps.boundary()
    plan, _ = gen(bd, ps.W)
    lim = gen.cfg.limits
    tau = torch.arange(1, 51, dtype=plan.dtype) / 50
    pe = pose_error(plan.end_pose(n_steps), bd.relative(), ps.W)
    dyn = lim.violation([plan.twist(tau=tau, order=i) for i in range(min(gen.s - 1, 2))])
    J = plan.energy(ps.W, gen.s)
    obj = J + 50.0 * plan.T
    finite = torch.isfinite(plan.normalized).all(-1).all(-1) & torch.isfinite(pe)
    return {"val_pose": float(pe.mean()), "val_pose_median": float(pe.median()), "val_dyn": float(dyn.mean()),
            "val_objective": float(obj.mean()), "val_log_objective": float(torch.log(obj).mean()),
            "val_T": float(plan.T.mean()), "val_finite": float(finite.double().mean())}


def _config_diff(a: dict, b: dict) -> str:
    """The keys where two nested config dicts differ, as ``key: a != b`` (first few)."""
    return "; ".join(loop.config_diff(a, b)[:6])


def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def train(run: RunConfig, resume: bool = True, log=print) -> tuple[dict, Generator]:
    """Run (or resume) training (module docstring); returns (last metrics, the trained generator)."""
    tc, lc = run.train, run.loss  # (thread policy is the caller's: the command sets tc.threads)
    rank, world = _dist()
    dtype = {"float32": torch.float32, "float64": torch.float64}[tc.dtype]
    out = Path(tc.out_dir)
    last = out / "last.pt"
    torch.manual_seed(_seed(tc.seed, "init"))
    gen = Generator(run.generator).to(dtype)
    cells_all = [(f, p) for f in FAMILIES for p in PHASES]
    start_lambda = None
    if tc.init:
        start = ckpt.read(tc.init)
        init_gen = Generator.from_checkpoint(start, tc.init)
        if init_gen.cfg != run.generator:
            raise ValueError(f"train.init {tc.init} was made with another [generator] config: "
                             f"{_config_diff(init_gen.cfg.to_dict(), run.generator.to_dict())}")
        gen.load_state_dict({k: v.to(dtype) for k, v in init_gen.state_dict().items()})
        found = {k: start["meta"].get("metrics", {}).get(f"lambda_{k}") for k in lc.lambda0}
        start_lambda = {k: float(v) for k, v in found.items() if v is not None}
    else:
        stats = draw(cells_all, tc.stats_problems, run.data, _seed(tc.seed, "stats"), dtype)
        gen.set_input_stats(features(stats.boundary(), stats.W, run.generator.embed_delta))
    val = draw(cells_all, tc.eval_per_cell * len(cells_all), run.data, _seed(tc.seed, "val"), dtype)
    opt = torch.optim.AdamW(gen.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    mult = Multipliers(lc, start_lambda)
    step0, elapsed0, metrics = 0, 0.0, {}
    meta = {"data": data_version(run.data, tc.dtype), "run": run.to_dict(), "world_size": world}
    if resume and last.exists():
        step0, elapsed0, metrics, mult_state = loop.resume_state(last, gen, opt, dtype,
                                                                 expect={k: meta[k] for k in ("data", "run")})
        mult = Multipliers(lc, mult_state)
        if rank == 0:
            log(f"resumed from {last} at step {step0}")
    model = torch.nn.parallel.DistributedDataParallel(gen) if world > 1 else gen
    per_rank = tc.batch // world + (1 if rank < tc.batch % world else 0)

    def batch_loss(step: int):
        nf, nph = stage_at(tc, step)
        cells = [(f, p) for f in FAMILIES[:nf] for p in PHASES[:nph]]
        ps = draw(cells, per_rank, run.data, _seed(tc.seed, step, rank), dtype, tc.family_weights)
        bd = ps.boundary()
        plan, _ = model(bd, ps.W)
        terms = loss_terms(plan, bd, ps.W, lc, run.generator.limits, run.generator.s, run.generator.variant,
                           with_el=step % lc.el_every == 0)
        return total_loss(terms, lc, mult, el_factor=float(lc.el_every))

    def after_step(step: int, means: dict) -> None:
        cons = {k: means[k] for k in ("pose", "dyn", "bnd") if k in means}
        if world > 1:
            t = torch.tensor([cons[k] for k in sorted(cons)], dtype=torch.float64)
            dist.all_reduce(t)
            cons = dict(zip(sorted(cons), (t / world).tolist()))
        mult.update(cons)

    def measure(step: int, elapsed: float, gnorm: float, means: dict):
        if rank != 0:
            return None
        nf, nph = stage_at(tc, step - 1)
        gen.eval()
        row = {"step": step, "elapsed_s": round(elapsed, 1), "stage": f"{nf}x{nph}", "lr": lr_at(tc, step - 1),
               "grad_norm": gnorm, **{f"train_{k}": v for k, v in means.items()},
               **{f"lambda_{k}": v for k, v in mult.values.items()}, **evaluate(gen, val)}
        gen.train()
        return row

    def postfix(step: int, means: dict) -> dict:
        nf, nph = stage_at(tc, step)
        return {"stage": f"{nf}x{nph}", "loss": f"{means['loss']:.3g}", "pose": f"{means.get('pose', 0):.3g}",
                "dyn": f"{means.get('dyn', 0):.3g}"}

    hooks = loop.Hooks(batch_loss=batch_loss, after_step=after_step, measure=measure, postfix=postfix,
                       extra_state=lambda: mult.state_dict())
    metrics, step, elapsed = loop.run(gen, model, opt, tc, hooks, meta=meta, desc="se3gym train", step0=step0,
                                elapsed0=elapsed0, metrics=metrics, main_process=rank == 0, log=log)
    if world > 1:  # the replicas must agree: largest parameter difference to rank 0
        diff = torch.zeros((), dtype=torch.float64)
        for p in gen.parameters():
            ref = p.detach().clone()
            dist.broadcast(ref, 0)
            diff = torch.maximum(diff, (p.detach() - ref).abs().max().double())
        dist.all_reduce(diff, op=dist.ReduceOp.MAX)
        metrics["ddp_param_max_diff"] = float(diff)
    if rank == 0 and tc.export:
        ckpt.save(gen, tc.export, {**meta, "metrics": metrics, "step": step, "elapsed_s": elapsed})
        log(f"exported {tc.export}")
    if world > 1:
        dist.barrier()
    return metrics, gen
