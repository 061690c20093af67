"""``se3gym bench env``: segments per second of ``SE3Waypoints-v0``, single and vectorized.

One step is one segment: the generator's proposal (network forward, completion), the flat reference,
the feasibility terms and the MuJoCo flight at 500 Hz. Per task (``--tasks``: the gentle ``ideal``
task and the ``agile`` default, agility 3.5 under the ``realistic`` preset), runs zero-residual
episodes on seeded courses in one process (the generator and model loaded outside the timing):
the single env, then the vector env with ``--num-envs`` lanes (``gymnasium.make_vec(...,
vectorization_mode="vector_entry_point")``: batched proposals, references and flights), in the same
run, and reports segments per second, their ratio, and simulated seconds per wall second.
Writes ``env.json`` and ``env.md``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from se3gym.bench.common import RESULTS_DIR, machine_info, markdown_table, write_results


#: The benchmark's tasks: WaypointsConfig overrides.
TASKS = {"gentle": {"physics": "ideal", "agility": 1.0}, "agile": {}}


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--generator", default="pretrained", help="pretrained | stage1 | stage2 | checkpoint path")
    parser.add_argument("--steps", type=int, default=200, help="single-env steps to time per task")
    parser.add_argument("--num-envs", type=int, default=64, help="lanes of the vector env (0: single env only)")
    parser.add_argument("--vector-steps", type=int, default=8, help="vector-env steps to time per task")
    parser.add_argument("--tasks", default="gentle,agile", help=f"comma-separated tasks of {sorted(TASKS)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--replan", type=float, default=None, help="replan fraction (default: no replanning)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="output folder")


def measure(env, steps: int, seed: int) -> dict:
    """Time ``steps`` zero-residual steps of ``env`` (resets included in the count of episodes)."""
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    env.reset(seed=seed)
    sim_time, episodes, t_reset = 0.0, 1, 0.0
    t0 = time.perf_counter()
    for i in range(steps):
        _, _, term, trunc, info = env.step(zero)
        sim_time += info["segment_time"]
        if term or trunc:
            t1 = time.perf_counter()
            env.reset(seed=seed + episodes)
            t_reset += time.perf_counter() - t1
            episodes += 1
    wall = time.perf_counter() - t0
    return {"steps": steps, "episodes": episodes, "wall_s": wall, "steps_per_s": steps / wall,
            "ms_per_step": 1e3 * wall / steps, "reset_share": t_reset / wall,
            "sim_s_per_wall_s": sim_time / wall, "mean_segment_time_s": sim_time / steps}


def measure_vector(venv, steps: int, seed: int) -> dict:
    """Time ``steps`` zero-residual steps of a vector env (autoresets included)."""
    n = venv.num_envs
    zero = np.zeros(venv.action_space.shape, dtype=np.float32)
    venv.reset(seed=seed)
    sim_time, ends = 0.0, 0
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, info = venv.step(zero)
        if "segment_time" in info:
            sim_time += float(info["segment_time"][info["_segment_time"]].sum())
        ends += int((term | trunc).sum())
    wall = time.perf_counter() - t0
    return {"num_envs": n, "steps": steps, "segments": n * steps, "episodes_ended": ends, "wall_s": wall,
            "steps_per_s": n * steps / wall, "ms_per_step": 1e3 * wall / steps, "sim_s_per_wall_s": sim_time / wall,
            "mean_segment_time_s": sim_time / max(n * steps, 1)}


def run(args: argparse.Namespace) -> int:
    import gymnasium
    import torch

    import se3gym  # noqa: F401  (registers the env)
    from se3gym.envs.segment import resolve_generator

    if args.steps < 1 or args.vector_steps < 1 or args.num_envs < 0:
        raise ValueError(f"--steps and --vector-steps must be >= 1 and --num-envs >= 0, got {args.steps}, "
                         f"{args.vector_steps}, {args.num_envs}")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = set(tasks) - set(TASKS)
    if unknown or not tasks:
        raise ValueError(f"--tasks must name some of {sorted(TASKS)}, got {args.tasks!r}")
    torch.set_num_threads(1)
    gen = resolve_generator(args.generator)
    results, rows = {}, []
    for task in tasks:
        kw = dict(TASKS[task], replan_fraction=args.replan)
        env = gymnasium.make("SE3Waypoints-v0", generator=gen, **kw)
        env.reset(seed=args.seed)
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))  # warm-up
        single = measure(env, args.steps, args.seed)
        env.close()
        rec = {"config": kw, "single": single}
        rows.append([task, "single", 1, single["steps_per_s"], 1.0, single["ms_per_step"], single["sim_s_per_wall_s"],
                     single["mean_segment_time_s"]])
        if args.num_envs:
            venv = gymnasium.make_vec("SE3Waypoints-v0", num_envs=args.num_envs, vectorization_mode="vector_entry_point",
                                      generator=gen, **kw)
            venv.reset(seed=args.seed)
            venv.step(np.zeros(venv.action_space.shape, dtype=np.float32))  # warm-up
            vec = measure_vector(venv, args.vector_steps, args.seed)
            venv.close()
            vec["ratio_to_single"] = vec["steps_per_s"] / single["steps_per_s"]
            rec["vector"] = vec
            rows.append([task, "vector", vec["num_envs"], vec["steps_per_s"], vec["ratio_to_single"],
                         vec["ms_per_step"], vec["sim_s_per_wall_s"], vec["mean_segment_time_s"]])
        results[task] = rec
    first = results[tasks[0]]["single"]
    payload = {"generator": args.generator, "replan_fraction": args.replan, "tasks": results,
               # the single env's figures of the first task at the top level (older readers)
               **{k: first[k] for k in ("steps", "episodes", "steps_per_s", "ms_per_step", "sim_s_per_wall_s",
                                        "mean_segment_time_s")}, "machine": machine_info()}
    md = ("# SE3Waypoints-v0 throughput\n\nZero-residual segments per second in one process; `single`: "
          "`gymnasium.make`, one course; `vector`: `gymnasium.make_vec(..., vectorization_mode=\"vector_entry_point\")`, "
          "N courses with batched proposals, references and flights (compiled closed loop, "
          "vehicles over the cores), measured in the same run. Tasks: `gentle` ideal physics at agility 1, "
          "`agile` the env's default (agility 3.5 under the `realistic` preset: shorter, faster segments).\n\n" + markdown_table(
              ["task", "env", "lanes", "segments/s", "x single", "ms/step", "sim s / wall s", "mean segment [s]"],
              rows))
    print(md)
    write_results(args.out, "env", payload, md)
    return 0
