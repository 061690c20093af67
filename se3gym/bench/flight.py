"""``se3gym bench flight``: tracking errors and real-time factor of the quad_sim flight loop.

Flies a fixed set of references with the default geometric controller on the Crazyflie model and
reports, per reference, RMS and max position error, RMS attitude error, thrust-saturation share,
and the real-time factor (simulated seconds per wall second, best of ``--repeats``, one process,
the model loaded once outside the timing). Writes ``flight.json`` and ``flight.md``.
"""
from __future__ import annotations

import argparse
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from se3gym.bench.common import RESULTS_DIR, machine_info, markdown_table, write_results


def cases(duration: float | None = None) -> dict[str, tuple]:
    """name -> (FlatReference, Disturbance or None, description); ``duration`` caps each [s]."""
    from quad_sim import Disturbance
    from quad_sim import reference as refs

    def T(default: float) -> float:
        return default if duration is None else min(default, duration)

    disturbed = Disturbance(wind_force=(0.02, -0.01, 0.0), mass_scale=1.1, inertia_scale=1.2,
                            position_noise=5e-4, velocity_noise=5e-3, attitude_noise=2e-3, rate_noise=1e-2, seed=0)
    return {
        "hover": (refs.hover(T=T(10.0)), None, "hold (0, 0, 1) m, 10 s"),
        "step": (refs.step(T=T(5.0), t_step=min(0.5, T(5.0) / 4)), None, "0.5 m set-point step in x at 0.5 s, 5 s"),
        "figure_eight": (refs.figure_eight(T=T(12.0)), None,
                         "1 m x 0.5 m figure-eight, 6 s period, yaw ±45°, 2 laps"),
        "fast_circle": (refs.circle(radius=1.0, period=1.5, laps=T(4.5) / 1.5), None,
                        "r = 1 m circle at 4.2 m/s (17.5 m/s^2), heading along velocity, 3 laps"),
        "figure_eight_disturbed": (refs.figure_eight(T=T(12.0)), disturbed,
                                   "figure-eight with 0.02 N wind, +10% mass, +20% inertia, sensor noise"),
    }


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="output folder")
    parser.add_argument("--duration", type=float, default=None, help="cap every reference at this many seconds")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats per reference (best counts)")


def run(args: argparse.Namespace) -> int:
    from quad_sim import GeometricController, Quadrotor, fly

    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    quad = Quadrotor.crazyflie()
    controller = GeometricController(quad.params)
    results, rows = {}, []
    for name, (ref, dist, desc) in cases(args.duration).items():
        best = np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            log = fly(ref, quad, controller, disturbance=dist)
            best = min(best, time.perf_counter() - t0)
        s = log.summary()
        t_step = ref.t[np.argmax(np.any(ref.x != ref.x[0], axis=1))] if name == "step" else ref.t[0]
        settle = log.settling_time(0.01, after=float(t_step))
        s.update(description=desc, wall_s=best, settle_1cm_s=settle if np.isfinite(settle) else None,
                 real_time_factor=s["duration_s"] / best, us_per_control_step=1e6 * best / len(log))
        results[name] = s
        rows.append([name, s["duration_s"], 1e3 * s["rms_position_error"], 1e3 * s["max_position_error"],
                     float(np.degrees(s["rms_attitude_error"])), "never" if settle == np.inf else settle,
                     s["saturation_share"],
                     "yes: " + s["crash_reason"] if s["crashed"] else "no", best, s["real_time_factor"]])
    header = ["reference", "sim s", "RMS err mm", "max err mm", "RMS att deg", "settle 1 cm s", "sat share",
              "crashed", "wall s", "RTF"]
    table = markdown_table(header, rows)
    payload = {
        "runner": "flight",
        "machine": machine_info(),
        "load_average_1min_at_end": os.getloadavg()[0],  # shared machine: timings scale with load
        "model": quad.source,
        "params": asdict(quad.params),
        "controller": asdict(controller.config),
        "dt_control_s": 0.002,
        "physics_timestep_s": quad.timestep,
        "repeats": args.repeats,
        "results": results,
    }
    md = ("# Flight benchmark\n\nGeometric SE(3) controller on the Crazyflie 2.1 Brushless model, control at 500 Hz, "
          f"physics at {1 / quad.timestep:.0f} Hz; RTF = simulated s per wall s (one core, best of {args.repeats}, "
          f"1-min load average {os.getloadavg()[0]:.1f} at the end); "
          "settle = time until the position error stays within 1 cm (after the step for `step`).\n\n"
          + table + "\n\n" + "\n".join(f"- `{k}`: {v['description']}" for k, v in results.items()))
    print(table)
    write_results(args.out, "flight", payload, md)
    return 0
