"""``se3gym bench RUNNER``: each runner prints a Markdown table and writes JSON + Markdown.

A runner module defines ``build_parser(parser)`` and ``run(args) -> int``; register it in ``RUNNERS``.
"""
from __future__ import annotations

import argparse
import importlib

RUNNERS: dict[str, tuple[str, str]] = {
    "geometry": ("se3gym.bench.geometry", "timings of the geometry core (exp/log, integration, energy, EL)"),
}


def build_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="runner", required=True, metavar="RUNNER")
    for name, (mod, help_) in RUNNERS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_runner_module=mod)
        importlib.import_module(mod).build_parser(p)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(args._runner_module).run(args) or 0)
