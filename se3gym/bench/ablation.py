"""``se3gym bench ablation``: loss and architecture variants trained on the same reduced budget
(paper, "Ablation and Model Variants", its two tables).

Each variant is the base training config (``--config``, default ``assets/configs/pretrain.toml``)
with one change, trained by the project's own :func:`se3gym.generator.train.train` for ``--steps``
steps (same seed, so the same data and initialization stream; the base curriculum), then evaluated
without refinement on the benchmark problems of :func:`se3gym.bench.methods.benchmark_problems`
(``--n`` per family) with :func:`se3gym.bench.methods.figures`:

==============  ====================  ===============================================
name            row                   change to the base config
==============  ====================  ===============================================
full            Ours (FiLM)           none
no-jm           w/o J_m               ``loss.w_energy = 0``
no-el           w/o E                 ``loss.w_el = 0``
no-time         w/o T                 ``loss.alpha_t = 0``
no-dyn          w/o c_dyn             ``loss.use_dyn = false``
lowrank         Ours (low-rank)       ``generator.network.cond = "lowrank"``
soft            Soft (FiLM)           ``generator.variant = "soft"``
soft-lowrank    Soft (low-rank)       both
start           Start (FiLM)          ``generator.variant = "start"``
start-lowrank   Start (low-rank)      both
==============  ====================  ===============================================

Runs go to ``--runs-dir/NAME`` (``last.pt``, ``log.csv``); ``--resume`` continues them. Writes
``ablation.json``, ``ablation.md`` and ``ablation_hist.png``.
"""
from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

from se3gym.bench.common import earlier_result, machine_info, markdown_table, write_results
from se3gym.bench.methods import (
    COLUMNS, _fmt, add_common_args, benchmark_problems, cell, command_line, figures, mean_std, parse_list,
    settings,
)

VARIANTS: dict[str, tuple[str, dict]] = {
    "full": ("Ours (FiLM)", {}),
    "no-jm": ("w/o J_m", {"loss.w_energy": 0.0}),
    "no-el": ("w/o E", {"loss.w_el": 0.0}),
    "no-time": ("w/o T", {"loss.alpha_t": 0.0}),
    "no-dyn": ("w/o c_dyn", {"loss.use_dyn": False}),
    "lowrank": ("Ours (low-rank)", {"generator.network.cond": "lowrank"}),
    "soft": ("Soft (FiLM)", {"generator.variant": "soft"}),
    "soft-lowrank": ("Soft (low-rank)", {"generator.variant": "soft", "generator.network.cond": "lowrank"}),
    "start": ("Start (FiLM)", {"generator.variant": "start"}),
    "start-lowrank": ("Start (low-rank)", {"generator.variant": "start", "generator.network.cond": "lowrank"}),
}
LOSS_TABLE = ("full", "no-jm", "no-el", "no-time", "no-dyn")
MODEL_TABLE = ("full", "lowrank", "soft", "soft-lowrank", "start", "start-lowrank")
FIGS = tuple((k, c) for k, c in COLUMNS if k != "time_s")


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser, 30, checkpoint_help="also evaluate this checkpoint as a reference row (default: none)")
    parser.add_argument("--config", type=Path, default=Path("assets/configs/pretrain.toml"), help="base training config")
    parser.add_argument("--steps", type=int, default=200, help="training steps of every variant (the reduced budget)")
    parser.add_argument("--batch", type=int, default=None, help="problems per step (default: the config's)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma list of " + ", ".join(VARIANTS))
    parser.add_argument("--runs-dir", type=Path, default=Path("runs/ablation"), help="training folders, one per variant")
    parser.add_argument("--resume", action="store_true", help="continue interrupted variant runs")
    parser.add_argument("--n-steps", type=int, default=64, help="Magnus-4 steps of the evaluated terminal pose")
    parser.add_argument("--n-points", type=int, default=100, help="collocation points of EL residual and violation")
    parser.add_argument("--variants-from", type=Path, default=None,
                        help="take the variant rows from this earlier ablation.json (same settings; nothing is "
                             "trained) and evaluate only --checkpoint: a new reference model against stored variants")


def variant_config(base, name: str, *, steps: int, out_dir: Path, batch: int | None = None, threads: int | None = None):
    """The base :class:`~se3gym.generator.train.RunConfig` with variant ``name``'s change and the
    reduced budget (``steps``, ``out_dir``, no export, no progress bar)."""
    from se3gym.generator.train import RunConfig

    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; one of {', '.join(VARIANTS)}")
    d = copy.deepcopy(base.to_dict())
    for dotted, value in VARIANTS[name][1].items():
        node, *path, key = dotted.split(".")
        target = d[node]
        for p in path:
            target = target[p]
        if key not in target:
            raise ValueError(f"variant {name}: the config has no field {dotted}")
        target[key] = value
    d["train"].update(steps=steps, out_dir=str(out_dir), export="", progress=False, stop_after=0)
    if batch is not None:
        d["train"]["batch"] = batch
    if threads is not None:
        d["train"]["threads"] = threads
    return RunConfig.from_dict(d)


def evaluate(gen, families, n: int, seed: int, n_steps: int, n_points: int) -> dict[str, list]:
    """Per-problem figures of ``gen``'s raw plans on the benchmark problems of every family."""
    import dataclasses

    gen.eval()
    gen.cfg = dataclasses.replace(gen.cfg, n_steps=n_steps)
    rec: dict[str, list] = {}
    for fam in families:
        ps = benchmark_problems(fam, n, seed)
        bd = ps.boundary()
        poly = gen.plan(bd, ps.W, warn=False)
        for k, v in figures(poly, bd, ps.W, gen.s, gen.cfg.limits, n_steps, n_points).items():
            rec.setdefault(k, []).extend(v.tolist())
        rec.setdefault("family", []).extend([fam] * len(ps))
    return rec


#: figures also given as medians: their means are dominated by the few WB/WCB problems with huge energies
MEDIANS = (("energy", "Energy (median)"), ("pose", "Pose (median)"))
HEADER = ["Model"] + [c for _, c in FIGS] + [c for _, c in MEDIANS]


def _median(values) -> float:
    import numpy as np

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("nan")


def _table(names, labels, records) -> str:
    rows = [[labels[v]] + [cell(records[v][k]) for k, _ in FIGS] + [_fmt(_median(records[v][k])) for k, _ in MEDIANS]
            for v in names if v in records]
    return markdown_table(HEADER, rows)


#: Settings an earlier ablation's variant rows must share with this run to be reused.
_REUSE_SETTINGS = ("n", "seed", "config", "steps", "batch", "n_steps", "n_points")


def _stored_variants(args: argparse.Namespace, variants: list[str]) -> dict:
    """The ``--variants-from`` file's payload, checked: same settings, every requested variant present."""
    stored, differ = earlier_result(args.variants_from, "--variants-from", "an ablation result file",
                                    _REUSE_SETTINGS, args)
    if differ:
        raise ValueError(f"--variants-from {args.variants_from} was made with other settings: " + ", ".join(differ))
    missing = [v for v in variants if v not in stored.get("samples", {}) or v not in stored.get("training", {})]
    if missing:
        raise ValueError(f"--variants-from {args.variants_from} has no rows for variants {missing}")
    return stored


def run(args: argparse.Namespace) -> int:
    import torch

    from se3gym.bench import plots
    from se3gym.bench.methods import load_generator
    from se3gym.generator.data import FAMILIES
    from se3gym.generator.train import RunConfig, train

    for name in ("n", "steps", "n_steps", "n_points", "threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.batch is not None and args.batch < 1:
        raise ValueError(f"--batch must be >= 1, got {args.batch}")
    variants = parse_list(args.variants, list(VARIANTS), "variants")
    base = RunConfig.from_toml(args.config)
    families = list(FAMILIES)
    labels = {v: VARIANTS[v][0] for v in variants}
    records, training = {}, {}
    stored = _stored_variants(args, variants) if args.variants_from is not None else None
    for v in variants:
        if stored is not None:
            records[v], training[v] = stored["samples"][v], stored["training"][v]
            continue
        run_cfg = variant_config(base, v, steps=args.steps, out_dir=Path(args.runs_dir) / v, batch=args.batch,
                                 threads=args.threads)
        t0 = time.perf_counter()
        metrics, gen = train(run_cfg, resume=args.resume, log=lambda msg: None)
        # the run's own clock (summed over resumed invocations), else this call's
        wall = float(metrics.get("elapsed_s", time.perf_counter() - t0))
        training[v] = {"wall_s": wall, "last_metrics": metrics, "config": run_cfg.to_dict()}
        torch.set_num_threads(args.threads)
        records[v] = evaluate(gen, families, args.n, args.seed, args.n_steps, args.n_points)
        print(f"{labels[v]}: trained {args.steps} steps in {training[v]['wall_s']:.0f} s; "
              f"pose {cell(records[v]['pose'])}, energy {cell(records[v]['energy'])}", flush=True)
    if args.checkpoint is not None:
        labels["checkpoint"] = f"Reference checkpoint ({Path(args.checkpoint).name})"
        records["checkpoint"] = evaluate(load_generator(args.checkpoint), families, args.n, args.seed,
                                         args.n_steps, args.n_points)
    summary = {v: {k: dict(zip(("mean", "std"), mean_std(records[v][k]))) for k, _ in FIGS} for v in records}
    for v in records:
        for k, _ in MEDIANS:
            summary[v][k]["median"] = _median(records[v][k])
    extra = ["checkpoint"] if "checkpoint" in records else []
    md = [f"# Ablation and model variants\n\nCommand: `{command_line('ablation', args)}`\n\n"
          f"Each variant: `{args.config}` with one change, trained "
          f"{args.steps} steps (batch {args.batch or base.train.batch}, seed {base.train.seed}); evaluated "
          f"without refinement on {args.n} problems per metric family (seed {args.seed}). Mean (std) per problem.\n"]
    if stored is not None:
        md.append(f"Variant rows as stored in `{args.variants_from}` (trained by `{stored['command']}`); the "
                  "reference row evaluated by this command.\n")
    if any(v in records for v in LOSS_TABLE):
        md += ["## Loss components\n", _table(list(LOSS_TABLE) + extra, labels, records)]
    if any(v in records for v in MODEL_TABLE):
        md += ["\n## Model variants\n", _table(list(MODEL_TABLE) + extra, labels, records)]
    md.append("\nEnergy J_3, E.L. = RMS |E_3|_W, Vel/Acc = dimensionless boundary-data error, Pose = "
              "|log(gT^-1 g_hat_T)|_W^2, T = duration [s], Dyn. viol. = c_dyn.")
    out = Path(args.out)
    plots.histograms({labels[v]: records[v] for v in records}, out / "ablation_hist.png",
                     title="Ablation variants, all families")
    text = "\n".join(md)
    print(text)
    result = {"machine": machine_info(), "command": command_line("ablation", args), "settings": settings(args),
              "labels": labels, "summary": summary, "training": training, "samples": records}
    write_results(out, "ablation", result, text)
    return 0
