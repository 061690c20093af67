"""``se3gym train --config FILE.toml``: curriculum training of the generator (see ``generator.train``)."""
from __future__ import annotations

import argparse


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
    from se3gym.generator.loop import check_outputs, wrote_outputs

    cfg = RunConfig.from_toml(args.config)
    over = {k: v for k, v in (("steps", args.steps), ("out_dir", args.out_dir), ("export", args.export)) if v is not None}
    if args.no_progress:
        over["progress"] = False
    if over:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **over))
    check_outputs(cfg.train, "train", force=args.force)
    import torch

    torch.set_num_threads(cfg.train.threads)  # the run's thread count: set here, by the command
    metrics, _ = train(cfg, resume=not args.no_resume, log=lambda m: print(m, flush=True))
    final = {k: metrics[k] for k in sorted(metrics) if k.startswith("val_")}
    if final:  # rank 0 only under torchrun
        print(final, flush=True)
        wrote_outputs(cfg.train)
    return 0
