"""``se3gym train --config FILE.toml``: curriculum training of the generator (see ``generator.train``)."""
from __future__ import annotations

import argparse
from pathlib import Path


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="TOML run config ([generator] [loss] [train] [data])")
    parser.add_argument("--no-resume", action="store_true", help="start afresh even if out_dir has last.pt")
    parser.add_argument("--steps", type=int, default=None, help="override train.steps")
    parser.add_argument("--out-dir", default=None, help="override train.out_dir")
    parser.add_argument("--export", default=None, help="override train.export (model-only checkpoint path)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--force", action="store_true",
                        help="let --export replace a shipped checkpoint (e.g. assets/generator.pt)")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from se3gym.generator.train import RunConfig, train
    from se3gym.outputs import check_dir, check_file, wrote

    cfg = RunConfig.from_toml(args.config)
    over = {k: v for k, v in (("steps", args.steps), ("out_dir", args.out_dir), ("export", args.export)) if v is not None}
    if args.no_progress:
        over["progress"] = False
    if over:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **over))
    check_dir(cfg.train.out_dir, stems=["last", "log"], force=args.force, what="run folder (train.out_dir)")
    if cfg.train.export:
        check_file(cfg.train.export, force=args.force, what="export (train.export)")
    import torch

    torch.set_num_threads(cfg.train.threads)  # the run's thread count: set here, by the command
    metrics, _ = train(cfg, resume=not args.no_resume, log=lambda m: print(m, flush=True))
    final = {k: metrics[k] for k in sorted(metrics) if k.startswith("val_")}
    if final:  # rank 0 only under torchrun
        print(final, flush=True)
        wrote(*(Path(cfg.train.out_dir) / n for n in ("last.pt", "log.csv") if (Path(cfg.train.out_dir) / n).exists()),
              cfg.train.export or None)
    return 0
