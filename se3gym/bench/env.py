"""``se3gym bench env``: environment steps per second of ``SE3Waypoints-v0``.

One step is one segment: the generator's proposal (network forward, completion), the flat reference,
the feasibility terms and the MuJoCo flight at 500 Hz. Runs zero-residual episodes on seeded
courses in one process (the generator and model loaded outside the timing), and reports steps per
second, the time split into planning and flight, and simulated seconds per wall second.
Writes ``env.json`` and ``env.md``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from se3gym.bench.common import RESULTS_DIR, machine_info, markdown_table, write_results


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--generator", default="pretrained", help="pretrained | stage1 | stage2 | checkpoint path")
    parser.add_argument("--steps", type=int, default=200, help="environment steps to time")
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


def run(args: argparse.Namespace) -> int:
    import gymnasium
    import torch

    import se3gym  # noqa: F401  (registers the env)
    from se3gym.envs.segment import resolve_generator

    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    torch.set_num_threads(1)
    gen = resolve_generator(args.generator)
    env = gymnasium.make("SE3Waypoints-v0", generator=gen, replan_fraction=args.replan)
    env.reset(seed=args.seed)
    env.step(np.zeros(env.action_space.shape, dtype=np.float32))  # warm-up
    r = measure(env, args.steps, args.seed)
    env.close()
    payload = {"generator": args.generator, "replan_fraction": args.replan, **r, "machine": machine_info()}
    md = "# SE3Waypoints-v0 throughput\n\n" + markdown_table(
        ["steps", "episodes", "steps/s", "ms/step", "sim s / wall s", "mean segment [s]"],
        [[r["steps"], r["episodes"], r["steps_per_s"], r["ms_per_step"], r["sim_s_per_wall_s"],
          r["mean_segment_time_s"]]])
    print(md)
    write_results(args.out, "env", payload, md)
    return 0
