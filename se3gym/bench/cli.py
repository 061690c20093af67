"""``se3gym bench RUNNER``: each runner prints a Markdown table and writes JSON + Markdown
(under ``runs/bench/`` unless ``--out`` says otherwise; replacing committed results in
``docs/results/`` takes ``--force``).

A runner module defines ``build_parser(parser)`` and ``run(args) -> int``; register it in ``RUNNERS``.
Runner modules are imported only when they run.
"""
from __future__ import annotations

import argparse
import importlib

RUNNERS: dict[str, tuple[str, str]] = {
    "geometry": ("se3gym.bench.geometry", "timings of the geometry core (exp/log, integration, energy, EL)"),
    "flight": ("se3gym.bench.flight", "quadrotor tracking errors and real-time factor (quad_sim)"),
    "generator": ("se3gym.bench.generator", "generator speed (batch / single plan, refinement) and speed-up over the reference"),
    "env": ("se3gym.bench.env", "SE3Waypoints-v0 environment steps per second (plan + flight per segment)"),
    "methods": ("se3gym.bench.methods", "the paper's benchmark: ours, refinement, optimizer, BVP-Opt, BVP-NN per metric family"),
    "speed": ("se3gym.bench.speed", "generator latency/throughput vs batch size, as ratios to the optimizer and baselines"),
    "ablation": ("se3gym.bench.ablation", "train loss/architecture variants on a reduced budget and compare them"),
}


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "runners:\n" + "\n".join(f"  {k:<10} {h}" for k, (_, h) in RUNNERS.items()) + (
        "\n\nRun 'se3gym bench RUNNER --help' for the options of one runner."
    )
    parser.add_argument("runner", choices=list(RUNNERS), metavar="RUNNER", help="one of: " + ", ".join(RUNNERS))
    parser.add_argument("runner_args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    name = args.runner
    module_name, help_ = RUNNERS[name]
    module = importlib.import_module(module_name)
    from se3gym.cli import HelpFormatter
    from se3gym.outputs import check_dir

    p = argparse.ArgumentParser(prog=f"se3gym bench {name}", description=help_, formatter_class=HelpFormatter)
    module.build_parser(p)
    p.add_argument("--force", action="store_true",
                   help="replace this runner's files in a protected folder (assets/, docs/results/)")
    ns = p.parse_args(args.runner_args)
    force = ns.force
    del ns.force  # not a setting of the run (runners record their settings)
    if getattr(ns, "out", None) is not None:  # checked before the work: writable, nothing shipped replaced
        check_dir(ns.out, stems=[name], force=force)
    return int(module.run(ns) or 0)
