"""``se3gym data``: generate the boundary-value problem dataset (see se3gym.generator.data_io)."""
from __future__ import annotations

import argparse
import os


def _default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def build_parser(parser: argparse.ArgumentParser) -> None:
    from se3gym.cli import int_range, name_list
    from se3gym.generator.data import FAMILIES, PHASES

    parser.add_argument("--out", required=True, help="dataset folder (created; a rerun resumes it)")
    parser.add_argument("--n", type=int_range(1), required=True, help="problems per (metric family, phase), split 80/10/10")
    parser.add_argument("--seed", type=int_range(0), default=0, help="run seed (default 0); same seed, same files")
    parser.add_argument("--workers", type=int_range(1, 256), default=_default_workers(),
                        help="processes (default: the CPUs this process may use)")
    parser.add_argument("--families", nargs="+", type=name_list(FAMILIES), default=[list(FAMILIES)], metavar="F",
                        help=f"metric families, comma- or space-separated (default all: {','.join(FAMILIES)})")
    parser.add_argument("--phases", nargs="+", type=name_list(PHASES), default=[list(PHASES)], metavar="P",
                        help=f"motion phases, comma- or space-separated (default all: {','.join(PHASES)})")
    parser.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    from se3gym.cli import flat
    from se3gym.generator.data_io import write_dataset
    from se3gym.outputs import check_dir

    args.families, args.phases = flat(args.families), flat(args.phases)
    check_dir(args.out, stems=["meta"], force=False, what="dataset folder (--out)")
    meta = write_dataset(args.out, args.n, seed=args.seed, families=args.families, phases=args.phases,
                         workers=args.workers, dtype=args.dtype, progress=not args.no_progress)
    print(f"wrote {meta.parent} ({len(args.families)} families x {len(args.phases)} phases x 3 splits, "
          f"{args.n} problems each (family, phase)); metadata in {meta}")
    return 0
