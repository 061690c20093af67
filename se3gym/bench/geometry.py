"""``se3gym bench geometry``: timings of the geometry core and the trajectory model.

Median wall-clock (and process CPU) times over ``--repeats`` (after two warm-up calls) for
``--batch`` random problems: SO(3)/SE(3) exp and log (on ``batch`` and on ``batch x steps`` elements, the
count one pose integration needs), pose integration with ``--steps`` steps (Magnus-4 and the
Euler product), the exact energy ``J_3``, the ``s = 3`` Euler-Lagrange residual at ``--points``
points, integration + residual together, and the same with a backward pass (a training step's
share). Polynomials have degree ``--degree`` with random normalised coefficients; metrics are
drawn from ``--family`` in body units. Writes ``geometry.json`` and ``geometry.md``.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch

from se3gym.bench.common import RESULTS_DIR, machine_info, markdown_table, write_results

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", type=int, default=512, help="trajectories per call (default 512)")
    parser.add_argument("--steps", type=int, default=64, help="integration steps (default 64)")
    parser.add_argument("--points", type=int, default=64, help="EL collocation points (default 64)")
    parser.add_argument("--degree", type=int, default=12, help="twist polynomial degree (default 12)")
    parser.add_argument("--family", default="WCB", help="metric family (default WCB)")
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per row (median reported)")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: leave as is)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="output folder")


def _time(fn, repeats: int) -> dict[str, float]:
    """Wall-clock median/min and process CPU-time median (less sensitive to other processes on a
    shared machine; with several torch threads it sums their time)."""
    for _ in range(2):
        fn()
    ts, cs = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return {"median_ms": 1e3 * statistics.median(ts), "min_ms": 1e3 * min(ts),
            "cpu_median_ms": 1e3 * statistics.median(cs)}


def cases(args: argparse.Namespace) -> list[tuple[str, int, object]]:
    """(name, elements, zero-argument callable) for every row of the table."""
    from se3gym.geometry import metrics, se3, so3
    from se3gym.trajectory import TwistPolynomial

    dtype = DTYPES[args.dtype]
    g = torch.Generator().manual_seed(args.seed)
    B, N, M = args.batch, args.steps, args.points
    W = metrics.sample(args.family, B, g, dtype=dtype)
    a = 0.5 * torch.randn(B, 6, args.degree + 1, generator=g, dtype=dtype)
    T = 0.5 + 2.0 * torch.rand(B, generator=g, dtype=dtype)
    poly = TwistPolynomial.from_normalized(a, T)
    tau = torch.arange(1, M + 1, dtype=dtype) / M
    rows: list[tuple[str, int, object]] = []
    for n in (B, B * N):
        w = torch.randn(n, 3, generator=g, dtype=dtype)
        xi = torch.randn(n, 6, generator=g, dtype=dtype)
        R, G = so3.exp(w), se3.exp(xi)
        rows += [
            ("so3.exp", n, lambda w=w: so3.exp(w)),
            ("so3.log", n, lambda R=R: so3.log(R)),
            ("se3.exp", n, lambda xi=xi: se3.exp(xi)),
            ("se3.log", n, lambda G=G: se3.log(G)),
        ]

    def train_step():
        p = TwistPolynomial.from_normalized(a.detach().requires_grad_(True), T)
        loss = p.end_pose(N).sum() + (p.el_residual(W, 3, tau=tau) ** 2).mean()
        loss.backward()

    rows += [
        (f"end pose, magnus4, {N} steps", B, lambda: poly.end_pose(N)),
        (f"end pose, euler, {N} steps", B, lambda: poly.end_pose(N, "euler")),
        (f"all poses, magnus4, {N} steps", B, lambda: poly.poses(N)),
        ("energy J_3 (exact quadrature)", B, lambda: poly.energy(W, 3)),
        (f"EL residual E_3, {M} points", B, lambda: poly.el_residual(W, 3, tau=tau)),
        (f"end pose + E_3 ({N} steps, {M} points)", B,
         lambda: (poly.end_pose(N), poly.el_residual(W, 3, tau=tau))),
        ("  same, forward + backward", B, train_step),
    ]
    return rows


def run(args: argparse.Namespace) -> int:
    for name in ("batch", "steps", "points", "repeats"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if not 3 <= args.degree <= 12:
        raise ValueError(f"--degree must be in 3..12, got {args.degree}")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    results = []
    for name, n, fn in cases(args):
        results.append({"name": name, "elements": n, **_time(fn, args.repeats)})
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if not k.startswith("_")}
    load = (load_before, os.getloadavg()[0])  # other processes on the machine skew the timings
    payload = {"config": config, "torch_threads": torch.get_num_threads(), "machine": machine_info(),
               "load_average_1min": list(load), "results": results}
    table = markdown_table(["operation", "elements", "median ms", "min ms", "CPU median ms"],
                           [(r["name"], r["elements"], r["median_ms"], r["min_ms"], r["cpu_median_ms"])
                            for r in results])
    md = (f"# Geometry core timings\n\nbatch {args.batch}, {args.steps} steps, {args.points} points, "
          f"degree {args.degree}, metric {args.family}, {args.dtype}, {torch.get_num_threads()} torch "
          f"thread(s), median of {args.repeats}; {payload['machine']['cpu']} "
          f"({payload['machine']['cpu_count']} CPUs), torch {payload['machine']['torch']}; "
          f"1-min load average {load[0]:.1f} before, {load[1]:.1f} after.\n\n{table}")
    print(md)
    write_results(args.out, "geometry", payload, md)
    return 0
