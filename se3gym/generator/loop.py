"""The one optimisation loop every training run here shares: the generator's pretraining
(:mod:`se3gym.generator.train`) and both quadrotor fine-tuning stages (:mod:`finetune.stage1`).

Per step: the learning rate of the schedule (:func:`lr_at`), the run's loss (its data source and
objective come in through :class:`Hooks`), a non-finite check, backward, gradient clipping, the
optimizer step, the run's own updates (augmented-Lagrangian multipliers); every ``eval_every`` steps
a metrics row (CSV and log line); atomic snapshots ``last.pt`` every ``checkpoint_every_s`` and at
the end, with the optimizer and the run's extra state, so a run resumes where it stopped; a stop
after ``max_minutes`` or ``stop_after`` steps; a tqdm bar.
"""
from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
from torch import Tensor

from se3gym.generator import checkpoint as ckpt

__all__ = ["RESUMABLE", "Hooks", "check_outputs", "config_diff", "lr_at", "resume_state", "run", "wrote_outputs"]


def lr_at(cfg, step: int) -> float:
    """Learning rate of step ``step`` (0-based): linear warm-up, then cosine from ``lr`` to ``lr_min``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    x = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * min(x, 1.0)))


@dataclass
class Hooks:
    """What a run brings to the loop.

    Attributes:
        batch_loss: ``step -> (loss, means)``: draw the step's data, plan, and the objective.
        after_step: ``(step, means)``, after the optimizer step (multiplier updates).
        measure: ``(step, elapsed_s, grad_norm, means) -> metrics row`` (None where this process
            writes no metrics, e.g. DDP ranks > 0).
        postfix: ``(step, means) -> dict`` shown on the progress bar.
        extra_state: ``() -> state`` saved with each snapshot as ``multipliers``.
        log_key: which metrics appear on the log line.
    """

    batch_loss: Callable[[int], tuple[Tensor, dict]]
    after_step: Callable[[int, dict], None] = lambda step, means: None
    measure: Callable[[int, float, float, dict], dict] | None = None
    postfix: Callable[[int, dict], dict] = field(
        default=lambda step, means: {"loss": f"{means['loss']:.3g}", "pose": f"{means.get('pose', 0):.3g}"})
    extra_state: Callable[[], dict] = dict
    log_key: Callable[[str], bool] = lambda key: True


def check_outputs(cfg, section: str, force: bool = False) -> None:
    """Before a run: its ``out_dir`` and ``export`` (of a ``LoopConfig`` in TOML section
    ``section``) can be written, and a shipped export is replaced only with ``force``."""
    from se3gym.outputs import check_dir, check_file

    check_dir(cfg.out_dir, stems=["last", "log"], force=force, what=f"run folder ({section}.out_dir)")
    if cfg.export:
        check_file(cfg.export, force=force, what=f"export ({section}.export)")


def wrote_outputs(cfg) -> None:
    """After a run: print the files it wrote (snapshot, CSV log, export)."""
    from se3gym.outputs import wrote

    out = Path(cfg.out_dir)
    wrote(*(out / n for n in ("last.pt", "log.csv") if (out / n).exists()),
          cfg.export if cfg.export and Path(cfg.export).exists() else None)


#: Loop settings a resumed run may change: how long it runs and how it reports and saves, not what
#: it trains (the schedule's length, ``steps``, may grow: a run is extended by resuming it).
RESUMABLE = ("steps", "eval_every", "checkpoint_every_s", "out_dir", "export", "threads", "max_minutes",
             "stop_after", "progress")


MISSING = "<missing>"


def config_diff(a, b, prefix: str = "", skip: tuple = (), missing_is_off: bool = False) -> list[str]:
    """The dotted keys where two nested config dicts differ, as ``key: a != b`` (``skip``: leaf
    names ignored at any depth). ``missing_is_off``: a key ``a`` lacks matches an off value of ``b``
    (0, False, "", None or empty: a setting added since ``a`` was written, at its off default)."""
    out = []
    for k in sorted(set(a) | set(b)):
        if k in skip:
            continue
        x, y = a.get(k, MISSING), b.get(k, MISSING)
        if isinstance(x, dict) and isinstance(y, dict):
            out += config_diff(x, y, f"{prefix}{k}.", skip, missing_is_off)
        elif x == MISSING and missing_is_off and _off(y):
            continue
        elif x != y:
            out.append(f"{prefix}{k}: {x!r} != {y!r}")
    return out


def _off(v) -> bool:
    if isinstance(v, dict):
        return all(_off(u) for u in v.values())
    return v is None or (not isinstance(v, str) and v == 0) or v in ("", [], ())


def resume_state(last: Path, gen, opt, dtype, expect: dict | None = None,
                 compat: Callable[[dict, dict], None] | None = None) -> tuple[int, float, dict, dict]:
    """Load the snapshot ``last`` into ``gen`` and ``opt``; (step, elapsed_s, metrics, extra state).

    ``expect``: the run's own settings (a part of its checkpoint meta, as JSON-like dicts): a snapshot
    whose meta disagrees anywhere but in :data:`RESUMABLE` was written by another run (an old
    experiment in the same ``out_dir``) and is refused, naming the keys, instead of being continued
    under the new settings. A setting the snapshot predates matches its off value (a term added
    since, at 0, trains what the snapshot's run did); ``compat(have, want)`` may fill in more of what
    an older snapshot lacks (the snapshot's side, ``have``) before the comparison."""
    snap = ckpt.read(last)
    if expect is not None:
        have = json.loads(json.dumps({k: snap["meta"].get(k, MISSING) for k in expect}, default=str))
        want = json.loads(json.dumps(expect, default=str))
        if compat is not None:
            compat(have, want)
        diff = config_diff(have, want, skip=RESUMABLE, missing_is_off=True)
        if diff:
            more = f" (and {len(diff) - 6} more)" if len(diff) > 6 else ""
            raise ValueError(f"{last} was written by a run with other settings: {'; '.join(diff[:6])}{more} "
                             f"(snapshot != this run). Start over with --no-resume, or give this run another "
                             f"out_dir")
    gen.load_state_dict({k: v.to(dtype) for k, v in snap["state_dict"].items()})
    opt.load_state_dict(snap["optimizer"])
    return int(snap["step"]), float(snap["elapsed_s"]), dict(snap["meta"].get("metrics", {})), snap["multipliers"]


def run(gen, model, opt, cfg, hooks: Hooks, *, meta: dict, desc: str, step0: int = 0, elapsed0: float = 0.0,
        metrics: dict | None = None, main_process: bool = True, log=print) -> tuple[dict, int, float]:
    """Run the loop from ``step0`` to ``cfg.steps`` (or a stop); returns (last metrics, step, elapsed_s).

    ``gen`` is the generator (its weights are snapshotted), ``model`` what is called in training (the
    generator or its DDP wrapper; the hooks call it), ``cfg`` a ``LoopConfig``.
    """
    out = Path(cfg.out_dir)
    last, log_path = out / "last.pt", out / "log.csv"
    metrics = dict(metrics or {})

    def snapshot(step: int, elapsed: float) -> None:
        if not main_process:
            return
        p = ckpt.payload(gen, {**meta, "metrics": metrics, "step": step, "elapsed_s": elapsed})
        p.update(optimizer=opt.state_dict(), multipliers=hooks.extra_state(), step=step, elapsed_s=elapsed)
        ckpt.atomic_save(p, last)

    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.steps, initial=step0, disable=not cfg.progress or not main_process, desc=desc,
               mininterval=5.0, dynamic_ncols=True)
    t_start = t_ckpt = time.perf_counter()
    step, elapsed = step0, elapsed0
    if step0 == 0 and main_process and log_path.exists():  # a fresh start (--no-resume) in a used out_dir:
        log_path.replace(log_path.with_name("log.old.csv"))  # its rows would follow the old run's
    while step < cfg.steps:
        for grp in opt.param_groups:
            grp["lr"] = lr_at(cfg, step)
        loss, means = hooks.batch_loss(step)
        if not math.isfinite(means["loss"]):
            raise FloatingPointError(f"non-finite loss at step {step}: {means}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(gen.parameters(), cfg.grad_clip))
        opt.step()
        hooks.after_step(step, means)
        step += 1
        elapsed = elapsed0 + time.perf_counter() - t_start
        bar.update(1)
        bar.set_postfix(**hooks.postfix(step - 1, means), refresh=False)
        if (step % cfg.eval_every == 0 or step == cfg.steps) and hooks.measure is not None:
            row = hooks.measure(step, elapsed, gnorm, means)
            if row is not None:
                metrics = row
                new = not log_path.exists()
                log_path.parent.mkdir(parents=True, exist_ok=True)
                with open(log_path, "a", newline="") as fh:
                    w = csv.DictWriter(fh, fieldnames=list(metrics), extrasaction="ignore")
                    if new:
                        w.writeheader()
                    w.writerow(metrics)
                log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items()
                             if hooks.log_key(k)))
        stop = elapsed > 60.0 * cfg.max_minutes or (cfg.stop_after > 0 and step - step0 >= cfg.stop_after)
        if time.perf_counter() - t_ckpt > cfg.checkpoint_every_s or step == cfg.steps or stop:
            snapshot(step, elapsed)
            t_ckpt = time.perf_counter()
        if stop:
            if main_process:
                log(f"stopping at step {step} (max_minutes={cfg.max_minutes}, stop_after={cfg.stop_after})")
            break
    bar.close()
    return metrics, step, elapsed
