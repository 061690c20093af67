"""``se3gym bench generator``: speed of the trained generator, and its speed-up over the reference.

Times (best of ``--repeats`` after one warm-up, this process, ``--threads`` torch threads; a plan
and its refined variants are timed in interleaved rounds, so the extra times compare like with like):

- batch plan + integration: ``gen.plan`` on ``--batch`` problems, then the poses on a
  ``n_steps``-step Magnus-4 grid (what a user needs to fly the plan);
- single plan: ``gen.plan`` on one problem (batch 1);
- refinement: the extra time of ``refine=True`` for the batch (default tolerance 1e-10, and the
  issue's 1e-6), and for one problem;
- the same batch plan and 1e-6 refinement on the torch paths (compiled kernels switched off,
  ``_torch`` rows), timed in the same rounds: the kernels' speed-up as a ratio;
- energy refinement: the extra time of ``refine="energy"`` (energy polish at the network's T, then
  the pose refinement) for the batch and for one problem, with the mean energy ``J_s`` before
  and after (pose-refined vs energy-refined plans of the same problems);
- the cheap mode (issue 18): ``gen.plan(..., refine="fast")`` whole (network, energy polish with T
  free, pose refinement) for the batch and for one problem, and the same on the torch paths
  (``_torch`` rows; the batch on the torch paths is timed once: seconds);
- the reference optimizer (:func:`se3gym.solvers.optimize`, free T) on ``--n-ref`` problems, one at
  a time; speed-up = reference seconds per problem / generator seconds per problem (batched and
  single).

Problems come from the sampler (seed ``--seed``, all families and phases, the stored splits'
distribution) unless ``--data DIR`` names a dataset folder (its test split is used). Writes
``generator.json`` and ``generator.md`` under ``--out``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from se3gym.bench.common import RESULTS_DIR, machine_info, markdown_table, write_results


# the speed aims on the 2-core CPU [ms] (``batch_*``: per batch of 512 problems)
TARGETS = {"batch_plan_integrate_ms": "<= 20", "single_plan_ms": "<= 2", "batch_refine_tol1e-6_extra_ms": "<= 5",
           "batch_fast_ms": "<= 50 (issue 18)", "single_fast_ms": "<= 5 (issue 18)"}


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, default=None, help="generator checkpoint (default: the shipped one)")
    parser.add_argument("--data", type=Path, default=None, help="dataset folder; its test split is used")
    parser.add_argument("--batch", type=int, default=512, help="batch size of the batched timings")
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (best counts)")
    parser.add_argument("--n-ref", type=int, default=3, help="problems solved by the reference optimizer (0: skip)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="output folder")


def _best(fn, repeats: int) -> float:
    return _best_interleaved([fn], repeats)[0]


def _best_interleaved(fns, repeats: int) -> list[float]:
    """Best time of each of ``fns`` over ``repeats`` rounds, one call of each per round (after one
    warm-up round): a busy spell on the machine then hits a plan and its refined variant alike, so
    the difference of two minima (the refinement's extra time) is not skewed by when each ran."""
    for fn in fns:
        fn()  # warm-up
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def problems(args, n: int):
    import torch

    from se3gym.generator.data import FAMILIES, PHASES
    from se3gym.generator.train import draw

    if args.data is not None:
        from se3gym.generator.data_io import load_dataset

        ps = load_dataset(args.data, "test")
        g = torch.Generator().manual_seed(args.seed)
        return ps[torch.randperm(len(ps), generator=g)[:n]]
    from se3gym.generator.data import DataConfig

    cells = [(f, p) for f in FAMILIES for p in PHASES]
    return draw(cells, n, DataConfig(), args.seed, torch.float32)


def _float32(ps):
    """The problem set in float32 (the shipped model's dtype; stored splits are float64)."""
    return type(ps)(**{k: (v.float() if v is not None and v.is_floating_point() else v) for k, v in ps.tensors().items()})


def run(args: argparse.Namespace) -> int:
    import torch

    from se3gym.generator import Generator
    from se3gym.geometry import metrics
    from se3gym.perf import allocator_tuned, openmp_spin_count
    from se3gym.trajectory import _kernels

    for name in ("batch", "repeats", "threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.n_ref < 0:
        raise ValueError(f"--n-ref must be >= 0, got {args.n_ref}")
    torch.set_num_threads(args.threads)
    gen = Generator.pretrained() if args.checkpoint is None else Generator.load(args.checkpoint)
    ps = _float32(problems(args, args.batch))
    bd, W = ps.boundary(), ps.W
    one_bd, one_W = ps[:1].boundary(), ps.W[:1]
    n_steps = gen.cfg.n_steps

    def batch_plan():
        poly = gen.plan(bd, W, warn=False)
        poly.poses(n_steps)

    def torch_only(fn):
        def wrapped():
            with _kernels.torch_paths():
                fn()
        return wrapped

    refine6 = lambda: gen.plan(bd, W, refine=True, tol=1e-6, warn=False).poses(n_steps)  # noqa: E731
    t_batch, t_batch_refine, t_batch_refine6, t_batch_torch, t_batch_refine6_torch = _best_interleaved(
        [batch_plan, lambda: gen.plan(bd, W, refine=True, warn=False).poses(n_steps), refine6,
         torch_only(batch_plan), torch_only(refine6)], args.repeats)
    t_single, t_single_refine = _best_interleaved(
        [lambda: gen.plan(one_bd, one_W, warn=False), lambda: gen.plan(one_bd, one_W, refine=True, warn=False)],
        args.repeats)
    t_batch_energy = _best(lambda: gen.plan(bd, W, refine="energy", warn=False).poses(n_steps), max(1, args.repeats // 2))
    t_single_energy = _best(lambda: gen.plan(one_bd, one_W, refine="energy", warn=False), args.repeats)
    fast_one = lambda: gen.plan(one_bd, one_W, refine="fast", warn=False)  # noqa: E731
    t_single_fast, t_single_fast_torch = _best_interleaved([fast_one, torch_only(fast_one)], args.repeats)
    t_batch_fast = _best(lambda: gen.plan(bd, W, refine="fast", warn=False), max(1, args.repeats // 2))
    t_batch_fast_torch = _best(torch_only(lambda: gen.plan(bd, W, refine="fast", warn=False)), 1)
    pose_refined, info = gen.plan(bd, W, refine=True, return_info=True, warn=False)
    energy_refined, info_e = gen.plan(bd, W, refine="energy", return_info=True, warn=False)
    W64 = metrics.regularize(W.double())  # float32 W is symmetric only to float32 rounding
    J_pose = pose_refined.to(torch.float64).energy(W64, gen.s)
    J_energy = energy_refined.to(torch.float64).energy(W64, gen.s)
    result = {
        "machine": machine_info(), "checkpoint": str(args.checkpoint or "assets/generator.pt"),
        "allocator_tuned": allocator_tuned(), "openmp_spin_count": openmp_spin_count(),
        "compiled_kernels": _kernels.enabled(),
        "batch": args.batch, "n_steps": n_steps,
        "batch_plan_integrate_ms": 1e3 * t_batch,
        "batch_refine_extra_ms": 1e3 * (t_batch_refine - t_batch),
        "batch_refine_tol1e-6_extra_ms": 1e3 * (t_batch_refine6 - t_batch),
        "batch_plan_integrate_torch_ms": 1e3 * t_batch_torch,
        "batch_refine_tol1e-6_extra_torch_ms": 1e3 * (t_batch_refine6_torch - t_batch_torch),
        "refine_tol1e-6_speedup_compiled_vs_torch": (t_batch_refine6_torch - t_batch_torch) / (t_batch_refine6 - t_batch),
        "single_plan_ms": 1e3 * t_single,
        "single_refine_extra_ms": 1e3 * (t_single_refine - t_single),
        "refine_iterations_max": info.max_iterations,
        "refine_iterations_mean": float(info.iterations.double().mean()),
        "raw_pose_error_mean": float(info.raw_pose_error.mean()),
        "refined_pose_error_max": float(info.pose_error.max()),
        "batch_energy_refine_extra_ms": 1e3 * (t_batch_energy - t_batch),
        "single_energy_refine_extra_ms": 1e3 * (t_single_energy - t_single),
        "energy_pose_refined_mean": float(J_pose.mean()),
        "energy_energy_refined_mean": float(J_energy.mean()),
        "energy_ratio_median": float((J_energy / J_pose).median()),
        "energy_refined_pose_error_max": float(info_e.pose_error.max()),
        "batch_fast_ms": 1e3 * t_batch_fast,
        "batch_fast_torch_ms": 1e3 * t_batch_fast_torch,
        "single_fast_ms": 1e3 * t_single_fast,
        "single_fast_torch_ms": 1e3 * t_single_fast_torch,
        "fast_speedup_compiled_vs_torch_batch": t_batch_fast_torch / t_batch_fast,
        "fast_speedup_compiled_vs_torch_single": t_single_fast_torch / t_single_fast,
    }
    if args.n_ref:
        from se3gym.generator.evaluate import reference

        ref = reference(problems(args, args.n_ref))
        t_ref = float(ref["time_s"].mean())
        result.update(reference_s_per_problem=t_ref, reference_success=float(ref["success"].mean()),
                      speedup_batched=t_ref / (t_batch / args.batch), speedup_single=t_ref / t_single)
    rows = [[k, v, TARGETS.get(k, "")] for k, v in result.items() if k != "machine"]
    table = markdown_table(["figure", "value", "target (issue 5 unless named; batch 512)"], rows)
    md = "# Generator speed\n\n" + table + "\n\n" + (
        f"Machine: {result['machine']['cpu']}, {result['machine']['cpu_count']} CPUs, torch "
        f"{result['machine']['torch']}, {args.threads} threads. Best of {args.repeats} after a warm-up "
        f"(plans and their refined variants in interleaved rounds). "
        f"Allocator tuned (`se3gym.perf`): {'yes' if result['allocator_tuned'] else 'no'}; OpenMP spin count "
        f"(`GOMP_SPINCOUNT`): {result['openmp_spin_count'] or 'default'}; compiled kernels "
        f"(`se3gym.trajectory._kernels`): {'on' if result['compiled_kernels'] else 'off'} (the `_torch` rows: off).")
    print(md)
    write_results(args.out, "generator", result, md)
    return 0
