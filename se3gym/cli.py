"""The single command ``se3gym``.

Each subcommand lives in its own module, imported only when it runs, so ``se3gym --help`` is fast.
A subcommand module defines ``build_parser(parser: argparse.ArgumentParser) -> None`` (adding its
arguments) and ``run(args: argparse.Namespace) -> int``.
To add a subcommand, add one line to ``COMMANDS``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help). Only subcommands that exist are listed.
COMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("se3gym.fly_cli", "plan a waypoint course with the generator and fly it in MuJoCo (the main job)"),
    "export": ("se3gym.export_cli", "a planned or flown course as Crazyflie piecewise polynomials (crazyswarm CSV)"),
    "primitives": ("se3gym.primitives_cli", "a motion-primitive library in one batched pass: PNG grid, .rrd, JSON"),
    "bench": ("se3gym.bench.cli", "run a benchmark: table on stdout, JSON/Markdown under docs/results/"),
    "data": ("se3gym.data_cli", "generate the boundary-value problem dataset (shards + meta.json)"),
    "train": ("se3gym.generator.train_cli", "train the trajectory generator (curriculum, checkpoints, resume)"),
    "finetune": ("finetune.cli", "two-stage quadrotor fine-tuning of the generator: 'finetune stage1|stage2|eval'"),
    "rl": ("policies.cli", "residual RL on SE3Waypoints-v0: 'rl train' (PPO/SAC) and 'rl eval' (vs zero residual)"),
}


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps descriptions as written and shows each option's default (unless its help already
    says it, or there is none to show)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        if (not action.option_strings or "default" in h.lower() or action.default in (None, False, [], ())
                or action.default is argparse.SUPPRESS):
            return h
        return h + " (default: %(default)s)"


def int_range(lo: int, hi: int | None = None):
    """An argparse ``type``: an int in ``[lo, hi]`` (no upper bound if ``hi`` is None); a bad value
    ends the command with argparse's message and exit status 2."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {'>= ' + str(lo) if hi is None else f'in {lo}..{hi}'}, got {v}")
        return v

    parse.__name__ = "int"
    return parse


def split_names(tokens, allowed, what: str) -> list[str]:
    """Names from ``allowed`` in ``tokens`` (a string or strings, each comma- or space-separated:
    ``"W0,WH"``, ``["W0", "WH"]`` and ``["W0,WH", "WB"]`` all give W0, WH), duplicates dropped;
    ``ValueError`` naming the option ``--what`` and the bad names otherwise."""
    toks = [tokens] if isinstance(tokens, str) else list(tokens)
    names = [t for tok in toks for t in str(tok).replace(",", " ").split()]
    bad = [t for t in names if t not in allowed]
    if bad or not names:
        raise ValueError(f"--{what}: {', '.join(bad) or repr(tokens)}: expected names from {', '.join(allowed)} "
                         "(comma- or space-separated)")
    return list(dict.fromkeys(names))


def name_list(choices) -> "callable":
    """An argparse ``type`` for ``nargs="+"`` options taking names from ``choices``, each token
    comma- or space-separated (``--families W0,WH WB`` is W0, WH, WB); returns the token's names.
    Flatten the resulting list of lists with :func:`flat`."""
    choices = tuple(choices)

    def parse(text: str) -> list[str]:
        try:
            return split_names(text, choices, "names")
        except ValueError as exc:  # argparse prefixes the option's name itself
            raise argparse.ArgumentTypeError(str(exc).removeprefix("--names: ")) from None

    parse.__name__ = "list"
    return parse


def flat(lists) -> list[str]:
    """``[["W0", "WH"], ["WB"]] -> ["W0", "WH", "WB"]`` (duplicates dropped, order kept)."""
    out: list[str] = []
    for x in lists:
        for n in ([x] if isinstance(x, str) else x):
            if n not in out:
                out.append(n)
    return out


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="se3gym",
        description="Learned SE(3) trajectories under left-invariant metrics, flown on a simulated quadrotor.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="subcommands:\n" + "\n".join(f"  {k:<12} {h}" for k, (_, h) in COMMANDS.items())
        + "\n\nRun 'se3gym COMMAND --help' for the options of one subcommand.",
    )
    p.add_argument("command", choices=sorted(COMMANDS), metavar="COMMAND", help="one of: " + ", ".join(COMMANDS))
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        top = _top_parser()
        if not argv or argv[0] in ("-h", "--help"):
            top.print_help()
            return 0
        top.parse_args(argv[:1])  # exits with argparse's error naming the valid choices
        return 2
    name = argv[0]
    from se3gym.perf import tune_from_env

    tune_from_env()  # before torch loads: short OpenMP spin, glibc keeps freed memory (se3gym.perf)
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"se3gym {name}", description=COMMANDS[name][1], formatter_class=HelpFormatter)
    module.build_parser(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"se3gym {name}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
