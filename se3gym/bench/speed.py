"""``se3gym bench speed``: generator latency and throughput against batch size, and the speed-up
over the reference optimizer and the baselines on the same problems.

For each batch size B in ``--batch-sizes`` (default 1 ... 4096): the median wall-clock time of
``gen.plan`` on B problems (after one warm-up call, ``--repeats`` calls), without and with
refinement; throughput = B / latency [problems/s]. Problems come from the sampler (all families
and phases, seed ``--seed``), float32 (the shipped model's dtype). The solvers (``--methods``)
solve the first ``--n`` problems (float64), one at a time, with the generator's T for the fixed-T
methods; their seconds per problem divided by the generator's seconds per problem at B give the
ratios in the table. Writes ``speed.json``, ``speed.md`` and ``speed.png``.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from se3gym.bench.common import machine_info, markdown_table, write_results
from se3gym.bench.methods import (
    METHODS, SOLVER_FUNCS, _call, add_common_args, checkpoint_info, command_line, load_generator, parse_list,
    settings, solver,
)

SOLVERS = [m for m in METHODS if m in SOLVER_FUNCS]


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser, 5, "problems solved by each solver (0: none)")
    parser.add_argument("--batch-sizes", default="1,4,16,64,256,1024,4096", help="comma list of batch sizes")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per batch size (median counts)")
    parser.add_argument("--methods", default=",".join(SOLVERS), help="solvers to compare: comma list of "
                        + ", ".join(SOLVERS) + " ('none' for none)")
    parser.add_argument("--max-iter", type=int, default=100, help="iteration budget of the solvers")
    parser.add_argument("--pinn-steps", type=int, default=1500, help="training steps of each BVP-NN instance")
    parser.add_argument("--n-steps", type=int, default=64, help="Magnus-4 steps (refinement and solvers)")


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _float(ps, dtype):
    return type(ps)(**{k: (v.to(dtype) if v is not None and v.is_floating_point() else v) for k, v in ps.tensors().items()})


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np
    import torch

    from se3gym.bench import plots
    from se3gym.generator.data import FAMILIES, PHASES, DataConfig
    from se3gym.generator.train import draw

    try:
        sizes = [int(x) for x in args.batch_sizes.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--batch-sizes must be a comma list of ints, got {args.batch_sizes!r}") from None
    if not sizes or min(sizes) < 1:
        raise ValueError(f"--batch-sizes must be ints >= 1, got {args.batch_sizes!r}")
    for name in ("repeats", "max_iter", "pinn_steps", "n_steps", "threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.n < 0:
        raise ValueError(f"--n must be >= 0, got {args.n}")
    methods = [] if args.methods == "none" else parse_list(args.methods, SOLVERS, "methods")
    missing = [m for m in methods if solver(m) is None]
    methods = [m for m in methods if m not in missing]
    torch.set_num_threads(args.threads)
    gen = load_generator(args.checkpoint)
    gen.cfg = dataclasses.replace(gen.cfg, n_steps=args.n_steps)
    cells = [(f, p) for f in FAMILIES for p in PHASES]
    ps64 = draw(cells, max(sizes + [args.n]), DataConfig(), args.seed, torch.float64)
    ps = _float(ps64, torch.float32)  # the generator is timed in its weights' dtype
    load = os.getloadavg()[0]  # other processes on the machine skew the timings
    rows, lat = [], {"plan": [], "plan + refinement": []}
    for B in sizes:
        bd, W = ps[:B].boundary(), ps.W[:B]
        t_raw = _median_time(lambda: gen.plan(bd, W, warn=False), args.repeats)
        t_ref = _median_time(lambda: gen.plan(bd, W, refine=True, warn=False), args.repeats)
        lat["plan"].append(t_raw)
        lat["plan + refinement"].append(t_ref)
        rows.append({"batch": B, "latency_ms": 1e3 * t_raw, "throughput_per_s": B / t_raw,
                     "latency_refine_ms": 1e3 * t_ref, "throughput_refine_per_s": B / t_ref})
        print(f"B={B}: {1e3 * t_raw:.3g} ms ({B / t_raw:.4g}/s), refined {1e3 * t_ref:.3g} ms", flush=True)
    solvers: dict[str, dict] = {}
    if methods and args.n:
        sub = ps64[:args.n]  # drawn in float64: a float32 round trip breaks orthonormality at 1e-8
        bd, W = sub.boundary(), sub.W
        T_gen = gen.plan(bd, W, warn=False).T
        for m in methods:
            times, ok = [], []
            for i in range(args.n):
                t0 = time.perf_counter()
                T = None if m == "opt-free" else float(T_gen[i])
                _, rep = _call(solver(m), bd[i], W[i], gen.s, T, gen.cfg.limits, args.max_iter, args.n_steps,
                               args.pinn_steps)
                times.append(time.perf_counter() - t0)
                ok.append(bool(rep.success))
            solvers[m] = {"s_per_problem": float(np.mean(times)), "std_s": float(np.std(times)),
                          "success_rate": 100.0 * float(np.mean(ok)), "times_s": times}
            print(f"{METHODS[m]}: {solvers[m]['s_per_problem']:.3g} s per problem", flush=True)
    for r in rows:
        for m, sv in solvers.items():
            r[f"ratio_{m}"] = sv["s_per_problem"] / (r["latency_ms"] / 1e3 / r["batch"])
            r[f"ratio_{m}_refine"] = sv["s_per_problem"] / (r["latency_refine_ms"] / 1e3 / r["batch"])
    header = ["Batch", "Latency [ms]", "Throughput [1/s]", "Latency refined [ms]", "Throughput refined [1/s]"]
    header += [f"{METHODS[m]} / ours (raw, refined)" for m in solvers]
    body = [[r["batch"], r["latency_ms"], r["throughput_per_s"], r["latency_refine_ms"], r["throughput_refine_per_s"]]
            + [f"{r[f'ratio_{m}']:.4g}, {r[f'ratio_{m}_refine']:.4g}" for m in solvers] for r in rows]
    sol_rows = [[METHODS[m], sv["s_per_problem"], sv["std_s"], f"{sv['success_rate']:.1f}"] for m, sv in solvers.items()]
    info = machine_info()
    md = (f"# Generator speed against batch size\n\nCommand: `{command_line('speed', args)}`\n\n"
          f"Median of {args.repeats} calls after a warm-up, "
          f"{args.threads} torch threads, {info['cpu']} ({info['cpu_count']} CPUs), torch {info['torch']}, "
          f"load average {load:.2f} at the start. "
          f"Ratios: solver seconds per problem / generator seconds per problem at that batch size "
          f"(solvers on the first {args.n} problems, one at a time, fixed-T ones with the generator's T).\n\n"
          + markdown_table(header, body))
    if sol_rows:
        md += "\n\n" + markdown_table(["Solver", "s per problem", "std [s]", "success [%]"], sol_rows)
    if missing:
        md += f"\n\nNot run (solver missing from se3gym.solvers): {', '.join(METHODS[m] for m in missing)}."
    out = Path(args.out)
    plots.speed_plot(sizes, lat, {METHODS[m]: sv["s_per_problem"] for m, sv in solvers.items()}, out / "speed.png",
                     title="Generator latency and throughput")
    result = {"machine": info, "checkpoint": checkpoint_info(args.checkpoint),
              "command": command_line("speed", args),
              "settings": settings(args),
              "load_average": load, "rows": rows, "solvers": solvers}
    print(md)
    write_results(out, "speed", result, md)
    return 0
