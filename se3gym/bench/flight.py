"""``se3gym bench flight``: tracking errors and real-time factor of the quad_sim flight loop.

Flies a fixed set of references with the default geometric controller on the Crazyflie model and
reports, per reference, RMS and max position error, RMS attitude error, thrust-saturation share,
and the real-time factor (simulated seconds per wall second, best of ``--repeats``, one process,
the model loaded once outside the timing). Then, per physics preset (``--physics``, default all of
``quad_sim.PRESETS``), the figure-eight, the fast circle and ``--courses`` random waypoint courses
planned by the shipped generator, each over ``--seeds`` seeds, with the plain geometric controller
(PD) and with the preset's controller (``quad_sim.controller_config``: integral action and drag
feed-forward outside the ideal world): tracking RMS / max, saturation, crash rate and the
real-time factor of the loop under that preset. Last, the flight loops timed against each other
in the same run (:func:`loop_timing`: the Python and the compiled loop, one vehicle and ``--batch``
vehicles, one thread and every core, physics at 1 kHz and 500 Hz). Writes ``flight.json`` and
``flight.md``.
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
                        help="vehicles of the BatchSimulator timings (the figure-eight each; 0: skip)")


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
          f"physics at {1 / quad.timestep:.0f} Hz, the default (compiled) flight loop; RTF = simulated s per wall s "
          f"(one core, best of {args.repeats}, "
          f"1-min load average {os.getloadavg()[0]:.1f} at the end); "
          "settle = time until the position error stays within 1 cm (after the step for `step`).\n\n"
          + table + "\n\n" + "\n".join(f"- `{k}`: {v['description']}" for k, v in results.items()))
    if args.batch < 0:
        raise ValueError(f"--batch must be >= 0, got {args.batch}")
    lt = loop_timing(quad, args.batch, args)
    payload["loops"] = lt
    ltable = loop_table(lt)
    md += ("\n\n## Flight loops\n\nThe figure-eight "
           f"({lt['sim_s']:.1f} s), timed per loop in this run (best of {args.repeats}): the numpy loop "
           "(`loop=\"python\"`, the reference) and the compiled closed loop (`quad_sim._loop`, the default: "
           "sensors, controller, aerodynamics and motors in one numba function around MuJoCo's own `mj_step`), "
           f"for one vehicle and for `BatchSimulator` fleets on 1 and {lt['cores']} threads; `500 Hz` physics is "
           "`Quadrotor.with_timestep(0.002)` (one physics step per control period: half the cost, and what it "
           "does to tracking is in the last column). Max pos diff: the largest position difference to the "
           "single Python loop's flight (the same flights to rounding).\n\n" + ltable)
    print(ltable)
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


def loop_timing(quad, n: int, args) -> dict:
    """Time the flight loops on the figure-eight (best of ``--repeats`` each, same process): the
    Python loop and the compiled loop for one vehicle, then ``n`` vehicles in a ``BatchSimulator``
    with the Python loop, the compiled loop on one thread and on every core, and the compiled loop
    with physics at 500 Hz (one physics step per control period). Each row's flights are compared
    with the single Python loop's (max position difference), the 500 Hz row by its tracking error."""
    from quad_sim import Simulator
    from quad_sim import _loop
    from quad_sim import reference as refs
    from quad_sim.batch import BatchSimulator

    ref = refs.figure_eight(T=12.0 if args.duration is None else min(12.0, args.duration))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    coarse = quad.with_timestep(0.002)
    compiled = _loop.available()
    plans = [("python", 1, quad, 1)]  # (loop, vehicles, model, threads)
    if compiled:
        plans += [("compiled", 1, quad, 1), ("compiled", 1, coarse, 1)]
    if n:
        plans += [("python", n, quad, 1)]
        if compiled:
            plans += [("compiled", n, quad, 1), ("compiled", n, quad, cores), ("compiled", n, coarse, cores)]
    rows, base = [], None
    for loop, vehicles, q, threads in plans:
        best, logs = np.inf, None
        for _ in range(args.repeats):
            if vehicles == 1:
                sim = Simulator(q, loop=loop)
                sim.reset_to_reference(ref)
                t0 = time.perf_counter()
                logs = [sim.fly(ref)]
            else:
                b = BatchSimulator(vehicles, q, loop=loop, threads=threads)
                for i in range(vehicles):
                    b.reset_to_reference(i, ref)
                t0 = time.perf_counter()
                logs = b.fly([ref] * vehicles)
            best = min(best, time.perf_counter() - t0)
        if base is None:
            base = logs[0]
        same_grid = q.timestep == quad.timestep
        rows.append({"loop": loop, "vehicles": vehicles, "physics_hz": round(1 / q.timestep), "threads": threads,
                     "sim_s": ref.duration, "wall_s": best, "vehicle_s_per_wall_s": vehicles * ref.duration / best,
                     "max_position_diff_to_python": (max(float(np.abs(lg.position - base.position).max()) for lg in logs)
                                                     if same_grid else None),
                     "rms_position_error_mm": 1e3 * float(np.mean([lg.rms_position_error for lg in logs]))})
    r0 = rows[0]["vehicle_s_per_wall_s"]
    for r in rows:
        r["ratio_to_python_single"] = r["vehicle_s_per_wall_s"] / r0
    return {"reference": "figure_eight", "sim_s": ref.duration, "cores": cores, "compiled_available": compiled,
            "rows": rows}


def loop_table(lt: dict) -> str:
    header = ["loop", "vehicles", "physics Hz", "threads", "wall s", "vehicle-s per wall s", "x python single",
              "max pos diff to python m", "RMS err mm"]
    return markdown_table(header, [[r["loop"], r["vehicles"], r["physics_hz"], r["threads"], r["wall_s"],
                                    r["vehicle_s_per_wall_s"], r["ratio_to_python_single"],
                                    "-" if r["max_position_diff_to_python"] is None else r["max_position_diff_to_python"],
                                    r["rms_position_error_mm"]] for r in lt["rows"]])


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
