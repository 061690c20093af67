"""``se3gym bench flight``: tracking errors and real-time factor of the quad_sim flight loop.

Flies a fixed set of references with the default geometric controller on the Crazyflie model and
reports, per reference, RMS and max position error, RMS attitude error, thrust-saturation share,
and the real-time factor (simulated seconds per wall second, best of ``--repeats``, one process,
the model loaded once outside the timing). Then, per physics preset (``--physics``, default all of
``quad_sim.PRESETS``), the figure-eight, the fast circle and ``--courses`` random waypoint courses
planned by the shipped generator, each over ``--seeds`` seeds, with the plain geometric controller
(PD) and with the preset's controller (``quad_sim.controller_config``: integral action and drag
feed-forward outside the ideal world): tracking RMS / max, saturation, crash rate and the
real-time factor of the loop under that preset. Writes ``flight.json`` and ``flight.md``.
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
    parser.add_argument("--physics", nargs="+", default=["ideal,realistic,windy"], metavar="PRESET",
                        help="physics presets of the per-preset table, comma- or space-separated ('none': skip it)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds (turbulence, noise, parameters) per preset case")
    parser.add_argument("--courses", type=int, default=3, help="random 4-waypoint courses per preset (0: none)")
    parser.add_argument("--batch", type=int, default=64,
                        help="vehicles of the BatchSimulator timing (the figure-eight each; 0: skip)")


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
    if args.batch < 0:
        raise ValueError(f"--batch must be >= 0, got {args.batch}")
    if args.batch:
        bt = batch_timing(quad, args.batch, results["figure_eight"]["real_time_factor"], args)
        payload["batch"] = bt
        md += (f"\n\n## Batched simulator\n\n`quad_sim.BatchSimulator`, {bt['n']} vehicles flying the figure-eight "
               f"({bt['sim_s']:.1f} s each) in lock-step, ideal physics, same process: "
               f"{bt['vehicle_s_per_wall_s']:.0f} simulated vehicle-seconds per wall second against "
               f"{bt['single_real_time_factor']:.0f} for the single-vehicle loop above ({bt['ratio_to_single']:.1f}x); "
               f"the same flights (max position difference to single simulators {bt['parity_max_position_diff']:.1e} m).")
    presets = [] if args.physics == ["none"] else _names(args.physics)
    if presets:
        per, ptable = preset_table(quad, presets, args)
        payload["presets"] = per
        md += ("\n\n## Per physics preset\n\nMean over " + f"{args.seeds} seeds (and {args.courses} random "
               "courses of 4 waypoints planned by the shipped stage-2 generator, refined); `pd` the plain "
               "geometric controller, `preset` the preset's controller (integral action k_i = 4 N/(m s) and "
               "drag feed-forward outside `ideal`, `quad_sim.controller_config`). RTF of the loop under the "
               "preset (aerodynamics and wind cost time).\n\n" + ptable)
        print(ptable)
    print(table)
    write_results(args.out, "flight", payload, md)
    return 0


def batch_timing(quad, n: int, single_rtf: float, args) -> dict:
    """Time ``n`` vehicles of the figure-eight in one ``BatchSimulator`` (best of ``--repeats``) and
    check two of them against single simulators."""
    from quad_sim import Simulator
    from quad_sim import reference as refs
    from quad_sim.batch import BatchSimulator

    ref = refs.figure_eight(T=12.0 if args.duration is None else min(12.0, args.duration))
    best, logs = np.inf, None
    for _ in range(args.repeats):
        b = BatchSimulator(n, quad)
        for i in range(n):
            b.reset_to_reference(i, ref)
        t0 = time.perf_counter()
        logs = b.fly([ref] * n)
        best = min(best, time.perf_counter() - t0)
    sim = Simulator(quad)
    sim.reset_to_reference(ref)
    single = sim.fly(ref)
    diff = max(float(np.abs(lg.position - single.position).max()) for lg in logs[:2])
    rate = n * ref.duration / best
    return {"n": n, "sim_s": ref.duration, "wall_s": best, "vehicle_s_per_wall_s": rate,
            "single_real_time_factor": single_rtf, "ratio_to_single": rate / single_rtf,
            "parity_max_position_diff": diff}


def _names(tokens) -> list[str]:
    from quad_sim import PRESETS
    from se3gym.cli import split_names

    return split_names(tokens, PRESETS, "physics")


def _course_references(n: int, duration: float | None):
    """``n`` seeded random courses planned by the shipped stage-2 generator (refined), as references."""
    from quad_sim import Quadrotor
    from se3gym.envs.course import random_course
    from se3gym.envs.segment import resolve_generator
    from se3gym.envs.synthesis import plan_course
    from se3gym.envs.units import PlanningUnits

    if n == 0:
        return {}
    gen = resolve_generator("stage2")
    quad, units = Quadrotor.crazyflie(), PlanningUnits()
    W = units.metric(quad.params.mass, quad.params.inertia)
    out = {}
    for i in range(n):
        plan = plan_course(random_course(4, seed=100 + i), lambda bd, W_: gen.plan(bd, W_, refine=True, warn=False),
                           W, units)
        ref = plan.reference(dt=0.01)
        if duration is not None and ref.duration > duration:
            ref = ref.resample(ref.t[0] + np.linspace(0.0, duration, max(int(duration / 0.01), 2)))
        out[f"course_{i}"] = ref
    return out


def preset_table(quad, presets: list[str], args) -> tuple[dict, str]:
    """The per-preset figures (module docstring): (JSON dict, Markdown table)."""
    import quad_sim
    from quad_sim import reference as refs

    if args.seeds < 1 or args.courses < 0:
        raise ValueError(f"--seeds must be >= 1 and --courses >= 0, got {args.seeds}, {args.courses}")
    T = (lambda d: d) if args.duration is None else (lambda d: min(d, args.duration))  # noqa: E731
    references = {"figure_eight": refs.figure_eight(T=T(12.0)),
                  "fast_circle": refs.circle(radius=1.0, period=1.5, laps=T(4.5) / 1.5)}
    courses = _course_references(args.courses, args.duration)
    groups = list(references.items()) + ([("random_courses", list(courses.values()))] if courses else [])
    out, rows = {}, []
    for name in presets:
        for ctrl_name in ("pd", "preset"):
            cfg = quad_sim.ControllerConfig() if ctrl_name == "pd" else quad_sim.controller_config(name)
            if ctrl_name == "preset" and name == "ideal":
                continue  # the same controller
            ctrl = quad_sim.GeometricController(quad.params, cfg)
            for label, ref in groups:
                refs_ = ref if isinstance(ref, list) else [ref]
                logs, wall, sim_s = [], 0.0, 0.0
                for r in refs_:
                    for seed in range(args.seeds):
                        t0 = time.perf_counter()
                        log = quad_sim.fly(r, quad, ctrl, disturbance=quad_sim.preset(name),
                                           rng=np.random.default_rng(seed))
                        wall += time.perf_counter() - t0
                        sim_s += log.duration
                        logs.append(log)
                rec = {"rms_position_error": float(np.mean([lg.rms_position_error for lg in logs])),
                       "max_position_error": float(np.max([lg.max_position_error for lg in logs])),
                       "saturation_share": float(np.mean([lg.saturation_share for lg in logs])),
                       "crash_rate": float(np.mean([lg.crashed for lg in logs])), "flights": len(logs),
                       "real_time_factor": sim_s / wall}
                out.setdefault(name, {}).setdefault(ctrl_name, {})[label] = rec
                rows.append([name, ctrl_name, label, 1e3 * rec["rms_position_error"], 1e3 * rec["max_position_error"],
                             rec["saturation_share"], rec["crash_rate"], rec["real_time_factor"]])
    header = ["preset", "controller", "reference", "RMS err mm", "max err mm", "sat share", "crash rate", "RTF"]
    return out, markdown_table(header, rows)
