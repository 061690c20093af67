"""``se3gym fly``: plan a waypoint course with the generator and fly it in MuJoCo.

By default: a seeded random racing course of 6 waypoints in the sprint regime (agility 4.2 on the
0.5 m planning unit, ``se3gym.envs.units.REGIMES``), planned segment by segment with the generator
fine-tuned for that regime (``assets/generator_quad_sprint.pt``), each plan solved onto the exact pose
with its attitude aligned to the thrust (``finetune.aligned``), its waypoints passed tilted into the
turn, fitted with the Crazyflie's poly4d pieces and flown by the geometric SE(3) controller on the
Crazyflie-class model, recorded to ``flight.rrd``; a summary table, and with ``--json`` a last line
of JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

#: A waypoint counts as reached when the flown path comes this close [m].
REACH_TOLERANCE = 0.05
#: Most waypoints of a random course (each is one planned and flown segment).
MAX_WAYPOINTS = 64
DEFAULT_WAYPOINTS = 6  # the main job's random course
DEFAULT_REGIME = "sprint"  # se3gym.envs.units.REGIMES: the main job flies a racing course at ~1.5 m/s
REGIME_NAMES = ("gentle", "agile", "sprint")  # REGIMES' keys (a test keeps them equal; parsing loads no torch)


def add_course_args(p: argparse.ArgumentParser) -> None:
    """The options that say which course is planned and how (shared with ``se3gym export``)."""
    from se3gym.cli import int_range

    p.add_argument("--course", type=Path, help="course file (.json or .toml, format in the README); "
                   "default: a random course")
    p.add_argument("--waypoints", type=int_range(1, MAX_WAYPOINTS), default=DEFAULT_WAYPOINTS,
                   help=f"waypoints of the random course, 1..{MAX_WAYPOINTS}")
    p.add_argument("--seed", type=int_range(0), default=0, help="seed of the random course and replanning")
    p.add_argument("--regime", choices=REGIME_NAMES, default=None,
                   help=f"flight regime (se3gym.envs.units.REGIMES; default {DEFAULT_REGIME}, or agile when --agility "
                        "is given, as before regimes existed): its planning units, random-course legs, pass "
                        "speed and fine-tuned model. gentle: agility 1, 0.25 m unit, legs 0.35-0.6 m (<= 0.5 m/s); "
                        "agile: the same courses at agility 3.5 (<= 1.75 m/s, 12 m/s^2, 10.5 rad/s); sprint: racing courses (legs "
                        "1-1.5 m whose horizontal direction turns <= 60 deg, 1.68 m/s through the waypoints, tilted into "
                        "the turn) at agility 4.2 on the 0.5 m unit (<= 4.2 m/s, 35 m/s^2, 12.6 rad/s in the planning limits), "
                        "planned thrust-aligned, flown as their poly4d fit")
    p.add_argument("--checkpoint", default="auto",
                   help="generator checkpoint: 'auto' (default: the regime's fine-tuned model; with the 0.25 m unit "
                        "'agile' at --agility >= 2, else 'stage2'), 'sprint' (assets/generator_quad_sprint.pt), "
                        "'sprint_stage1', "
                        "'agile' (fine-tuned at agility 3.5, assets/generator_quad_agile.pt), 'stage2' (fine-tuned "
                        "in the gentle regime, assets/generator_quad_stage2.pt), 'stage1', 'pretrained' "
                        "(assets/generator.pt) or a path")
    p.add_argument("--replan", type=float, nargs="?", const=0.3, default=None, metavar="FRACTION",
                   help="replan at this fraction of every segment towards a moved goal (default 0.3 if given)")
    p.add_argument("--no-refine", action="store_true", help="fly the raw network plans (no exact-pose refinement)")
    from se3gym.envs.course import WAYPOINT_ATTITUDES

    p.add_argument("--waypoint-attitude", choices=WAYPOINT_ATTITUDES, default=None,
                   help="how intermediate waypoints (without given twists) are passed: 'level', or 'thrust': tilted "
                        "with the acceleration of the turn through them, with the body rates that turn needs "
                        "(se3gym.envs.course.pass_through); default: the regime's (thrust for sprint, level otherwise)")
    p.add_argument("--align", action=argparse.BooleanOptionalAction, default=None,
                   help="thrust-aligned planning (finetune.aligned; default: the regime's, on for sprint): instead of "
                        "the exact-pose refinement's minimum-norm correction, each plan is solved onto the exact pose "
                        "with its attitude turned to the thrust its translation needs (the attitude the vehicle "
                        "flies), its translation and heading held near the network's, a flat hover at a rest end; "
                        "0.3-0.4 s per segment. Sprint regime, 50 held-out courses: planned-vs-flown attitude error "
                        "3.2 deg instead of 11.9 with --no-align, at 0.98 %% rotor saturation against 0.74 %%")
    p.add_argument("--agility", type=float, default=None,
                   help="planning time unit 1/agility (default: the regime's): speeds x agility (<= 0.5 m/s at 1 "
                        "with the 0.25 m unit), accelerations x agility^2 (<= 1 m/s^2), body rates x agility "
                        "(<= 3 rad/s), durations / agility; 3.5 with the 0.25 m unit reaches 1.75 m/s, 12 m/s^2, "
                        "10.5 rad/s, and 4.2 with the sprint regime's 0.5 m unit 4.2 m/s, 35 m/s^2, 12.6 rad/s; the pass speed "
                        "scales with it")


def build_parser(p: argparse.ArgumentParser) -> None:
    add_course_args(p)
    p.add_argument("--physics", choices=("ideal", "realistic", "windy"), default="ideal",
                   help="the world flown in (quad_sim.presets): ideal; realistic (drag, light turbulence, mocap "
                        "noise, 10 ms latency, +-10 %% parameters); windy (outdoor wind and gusts)")
    p.add_argument("--reference", choices=("auto", "plan", "poly4d"), default="auto",
                   help="what the controller tracks: the planned segments laid end to end ('plan'), or their "
                        "poly4d fit, continuous through snap, as the Crazyflie flies an upload (se3gym export; "
                        "'poly4d'); 'auto': the regime's (poly4d for sprint, plan otherwise)")
    p.add_argument("--wind", type=float, nargs=3, default=None, metavar=("FX", "FY", "FZ"),
                   help="constant wind force on the vehicle [N], world frame")
    p.add_argument("--rrd", type=Path, default=Path("flight.rrd"), help="Rerun recording to write")
    p.add_argument("--no-rrd", action="store_true", help="do not write a recording")
    p.add_argument("--png", type=Path, default=None, help="also save a picture of the flight (matplotlib PNG)")
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer on the recording")
    p.add_argument("--json", action="store_true", help="print a last line of JSON")
    p.add_argument("--force", action="store_true", help="replace an existing file under assets/ or docs/results/")


AGILE_FROM = 2.0  # --checkpoint auto flies the agile fine-tuned model from this agility on (0.25 m unit)


def checkpoint_name(name: str, agility: float, regime_name: str = DEFAULT_REGIME) -> str:
    """``--checkpoint``'s model: ``auto`` is the regime's fine-tuned model; with the 0.25 m length unit
    (gentle and agile regimes) ``agile`` at ``agility >= AGILE_FROM``, else ``stage2`` (each fine-tuned
    for its setting: the network does not see the agility)."""
    from se3gym.envs.units import QUAD_LENGTH_UNIT, regime

    if name != "auto":
        return name
    r = regime(regime_name)
    if r.length_unit == QUAD_LENGTH_UNIT:  # the gentle and agile regimes share their courses' units
        r = regime("agile" if agility >= AGILE_FROM else "gentle")
    return r.checkpoint


def load_generator(name: str):
    """The generator for ``--checkpoint``: a shipped name or a checkpoint path."""
    from se3gym.envs.segment import CHECKPOINTS
    from se3gym.generator import Generator
    from se3gym.paths import ASSETS

    path = ASSETS / CHECKPOINTS[name] if name in CHECKPOINTS else Path(name)
    if not path.is_file():
        raise FileNotFoundError(f"generator checkpoint not found: {path}")
    return Generator.load(path)


def waypoints_reached(position: np.ndarray, goals: np.ndarray, tol: float = REACH_TOLERANCE) -> int:
    """How many goals (in order) the flown ``position`` (N, 3) passed within ``tol`` [m]."""
    i = 0
    for k, g in enumerate(goals):
        d = np.linalg.norm(position[i:] - g[:3, 3], axis=1)
        hit = np.nonzero(d <= tol)[0]
        if hit.size == 0:
            return k
        i += int(hit[0])
    return len(goals)


def plan_from_args(args: argparse.Namespace):
    """Plan the course the :func:`add_course_args` options name: (course, CoursePlan in SI, the
    vehicle, per plan the refined plans that stopped above tolerance (with ``--align``: the plans that
    fell back to the refined plan), planning wall time [s])."""
    import quad_sim
    from se3gym.envs.course import check_twist_limits, load_course
    from se3gym.envs.synthesis import plan_course
    from se3gym.envs.units import regime

    if args.replan is not None and not 0.0 < args.replan < 1.0:
        raise ValueError(f"--replan must be a fraction in (0, 1), got {args.replan}")
    if args.align and args.no_refine:
        raise ValueError("--align and --no-refine exclude each other: aligned plans land on the exact pose")
    if args.regime is None:  # --agility alone keeps its meaning from before the regimes: the 0.25 m unit
        args.regime = "agile" if args.agility is not None else DEFAULT_REGIME
    r = regime(args.regime)
    if args.align is None:  # the regime's, except that raw plans (--no-refine) are not aligned
        args.align = r.align and not args.no_refine
    if args.waypoint_attitude is None:
        args.waypoint_attitude = r.waypoint_attitude
    if args.agility is None:
        args.agility = r.agility
    if not (np.isfinite(args.agility) and args.agility > 0):
        raise ValueError(f"--agility must be a finite number > 0, got {args.agility}")
    units = r.units(args.agility)
    course = (load_course(args.course) if args.course
              else r.course(args.waypoints, seed=args.seed))
    args.checkpoint = checkpoint_name(args.checkpoint, args.agility, args.regime)  # what the JSON and the report name
    gen = load_generator(args.checkpoint)
    gen.eval()
    quad = quad_sim.Quadrotor.crazyflie()
    check_twist_limits(course, gen.cfg.limits, units)
    W = units.metric(quad.params.mass, quad.params.inertia)
    refine = not args.no_refine
    not_converged: list[int] = []  # per plan: refined plans that stopped above the pose tolerance
    if args.align:
        from finetune.aligned import AlignedPlanner

        aligned = AlignedPlanner(gen, quad.params, units)

        def planner(bd, W_, R0):
            poly = aligned(bd, W_, R0=R0)
            not_converged.append(sum(int(r["fallback"]) for r in aligned.last))  # with --align: fallbacks
            return poly

        planner.needs_start_attitude = True
    else:
        def planner(bd, W_):
            poly, info = gen.plan(bd, W_, refine=refine, return_info=True, warn=False)
            if refine:
                not_converged.append(int((~info.converged).sum()))
            return poly

    from se3gym.generator.plan import kernels_cached, warm_up

    if kernels_cached() is False:
        print("compiling the planning kernels (the first run after an install, about 30 s; cached on disk) ...",
              flush=True)
    compile_s = warm_up(gen)  # the compiled kernels, outside the planning time
    if compile_s > 1.0:
        print(f"compiled the planning kernels in {compile_s:.0f} s")
    t0 = time.perf_counter()
    plan = plan_course(course, planner, W, units, replan_fraction=args.replan, seed=args.seed,
                       pass_speed=r.pass_speed_at(args.agility),
                       waypoint_attitude=args.waypoint_attitude)
    return course, plan, quad, not_converged, time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    import torch

    from se3gym.envs.units import regime

    import quad_sim
    from se3gym import outputs

    # every output path and input is checked before the work
    if not args.no_rrd:
        outputs.check_file(args.rrd, force=args.force, what="recording (--rrd)")
    if args.png:
        outputs.check_file(args.png, force=args.force, what="picture (--png)")
    torch.set_num_threads(1)
    course, plan, quad, not_converged, plan_s = plan_from_args(args)
    reg = regime(args.regime)  # (resolved by plan_from_args)
    refine = not args.no_refine
    if args.reference == "auto":
        args.reference = "poly4d" if reg.smooth else "plan"
    ref = plan.reference(dt=0.01, smooth=args.reference == "poly4d")
    extra = {"wind_force": tuple(args.wind)} if args.wind else {}
    disturbance = quad_sim.preset(args.physics, seed=args.seed, **extra)
    controller = quad_sim.GeometricController(quad.params, quad_sim.controller_config(args.physics))
    t1 = time.perf_counter()
    log = quad_sim.fly(ref, quad, controller, disturbance=disturbance)
    fly_s = time.perf_counter() - t1
    reached = waypoints_reached(log.position, plan.goals)
    t_plan, g_plan = plan.planned_poses(dt=0.01)
    t_plan = t_plan + float(ref.t[0])  # on the flight's clock
    att = np.degrees(log.planned_vs_flown_attitude(t_plan, g_plan[:, :3, :3]))
    rrd = None
    if not args.no_rrd:
        rrd = str(log.to_rerun(args.rrd, waypoints=plan.goals[:, :3, 3], plan=(t_plan, g_plan)))
    summary = {
        "waypoints": course.K,
        "waypoints_reached": reached,
        "rms_tracking_error": float(log.rms_position_error),
        "max_tracking_error": float(log.max_position_error),
        "total_time": float(plan.total_time),
        "flown_time": float(log.duration),
        "plan_ms_per_segment": plan.plan_ms_per_segment(),
        "segments": len(plan.segments),
        "plan_terminal_error_max": float(plan.terminal_errors().max()),
        "refine_not_converged": 0 if args.align else int(sum(not_converged)),
        "align": bool(args.align),
        "waypoint_attitude": args.waypoint_attitude,
        "align_fallbacks": int(sum(not_converged)) if args.align else 0,
        "crashed": bool(log.crashed),
        "crash_reason": log.crash_reason,
        "saturation_share": float(log.saturation_share),
        "checkpoint": args.checkpoint,
        "physics": args.physics,
        "agility": args.agility,
        "regime": args.regime,
        "reference": args.reference,
        "length_unit": reg.length_unit,
        "mean_speed": float(np.mean(np.linalg.norm(log.velocity, axis=1))),
        "max_speed": float(np.linalg.norm(log.velocity, axis=1).max()),
        "attitude_error_deg": float(att.mean()),
        "attitude_error_max_deg": float(att.max()),
        "refine": refine,
        "replan": args.replan,
        "seed": args.seed,
        "rrd": rrd,
        "wall_s": {"plan": plan_s, "fly": fly_s},
    }
    if args.png:
        summary["png"] = str(plot_flight(log, plan.goals, args.png, plan_poses=(t_plan, g_plan), attitude_deg=att))
    _print_table(summary)
    outputs.wrote(rrd, summary.get("png"))
    if args.spawn and rrd:
        import subprocess

        subprocess.Popen([sys.executable, "-m", "rerun", rrd])  # the viewer shipped with rerun-sdk
    if args.json:
        print(json.dumps(summary))
    return 1 if log.crashed else 0


def _print_table(s: dict) -> None:
    rows = [
        ("waypoints reached", f"{s['waypoints_reached']} / {s['waypoints']}"),
        ("tracking error RMS / max", f"{1e3 * s['rms_tracking_error']:.1f} mm / {1e3 * s['max_tracking_error']:.1f} mm"),
        ("planned-vs-flown attitude", f"{s['attitude_error_deg']:.2f} deg mean / {s['attitude_error_max_deg']:.2f} deg max"),
        ("speed mean / max", f"{s['mean_speed']:.2f} m/s / {s['max_speed']:.2f} m/s"),
        ("course time", f"{s['total_time']:.2f} s ({s['segments']} segments)"),
        ("planning time per segment", f"{s['plan_ms_per_segment']:.1f} ms"),
        ("plan terminal error (max)", f"{s['plan_terminal_error_max']:.2e} m"),
        ("refinement not converged", f"{s['refine_not_converged']} of {s['segments']} plans"
         if s["refine"] and not s.get("align") else "-"),
        *([("thrust-aligned plans", f"{s['segments'] - s['align_fallbacks']} of {s['segments']} (the others: the "
                                    "refined plan)")] if s.get("align") else []),
        ("thrust saturation", f"{100 * s['saturation_share']:.1f} % of steps"),
        ("crashed", f"yes: {s['crash_reason']}" if s["crashed"] else "no"),
        ("recording", s["rrd"] or "-"),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"se3gym fly — {s['regime']} regime (agility {s['agility']:g}, {s['length_unit']:g} m unit), checkpoint "
          f"{s['checkpoint']}, {s['physics']} physics, {s['reference']} reference, seed {s['seed']}"
          + (f", replanning at {s['replan']:.2f}" if s["replan"] else ""))
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
    if s["rrd"]:
        print(f"  watch it: rerun {s['rrd']}")


def plot_flight(log, goals: np.ndarray, path: Path, plan_poses=None, attitude_deg=None, n_frames: int = 10) -> Path:
    """Save a picture of a flight: the path in 3D with the waypoints and, given ``plan_poses`` (the
    plan's times and (M, 4, 4) poses on the flight's clock), body frames (x red, y green, z blue
    triads) of the plan (thin) and of the flight (thick) at ``n_frames`` instants; then the
    position error and the planned-vs-flown attitude error over time (``attitude_deg``, per
    sample; computed from ``plan_poses`` when not given)."""
    fig = flight_figure(log, goals, plan_poses, attitude_deg, n_frames)
    import matplotlib.pyplot as plt  # (after flight_figure has chosen the backend)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def flight_figure(log, goals: np.ndarray, plan_poses=None, attitude_deg=None, n_frames: int = 10):
    """The matplotlib figure of :func:`plot_flight` (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_att = plan_poses is not None
    fig = plt.figure(figsize=(15 if with_att else 10.5, 4.8))
    grid = fig.add_gridspec(1, 3 if with_att else 2, width_ratios=(1.5, 1, 1) if with_att else (1.5, 1), wspace=0.3)
    ax = fig.add_subplot(grid[0], projection="3d")
    ref = log.ref_position
    ax.plot(*ref.T, "--", color="0.5", lw=1, label="plan")
    ax.plot(*log.position.T, color="tab:blue", lw=1.5, label="flown")
    ax.scatter(*goals[:, :3, 3].T, color="tab:red", s=30, label="waypoints")
    ax.scatter(*log.position[0], color="k", s=20, label="start")
    if with_att:
        t_plan, g_plan = plan_poses
        span = np.ptp(np.vstack([log.position, ref]), axis=0).max()
        L = 0.06 * max(span, 0.1)  # triad arm length
        colors = ("tab:red", "tab:green", "tab:blue")
        for t in np.linspace(log.t[0], log.t[-1], n_frames):
            k = min(int(np.searchsorted(log.t, t)), len(log) - 1)
            j = min(int(np.searchsorted(t_plan, t)), len(t_plan) - 1)
            for origin, R, lw, alpha in ((g_plan[j, :3, 3], g_plan[j, :3, :3], 0.8, 0.5),
                                         (log.position[k], log.rotation[k], 1.8, 1.0)):
                for a in range(3):
                    ax.plot(*np.stack([origin, origin + L * R[:, a]]).T, color=colors[a], lw=lw, alpha=alpha)
        ax.set_title("body frames: plan (thin) and flown (thick)", fontsize=9)
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
    pts = np.vstack([log.position, ref, goals[:, :3, 3]])
    ax.set_box_aspect(np.maximum(np.ptp(pts, axis=0), 0.35 * np.ptp(pts, axis=0).max()))  # near-equal metres (a flat course keeps some height)
    ax.legend(loc="upper left", fontsize=8)
    ax2 = fig.add_subplot(grid[1])
    ax2.plot(log.t, 1e3 * log.position_error_norm, color="tab:blue")
    ax2.set_xlabel("time [s]"), ax2.set_ylabel("position error [mm]")
    ax2.set_title(f"RMS {1e3 * log.rms_position_error:.2f} mm, max {1e3 * log.max_position_error:.2f} mm")
    ax2.grid(alpha=0.3)
    if with_att:
        att = attitude_deg if attitude_deg is not None else \
            np.degrees(log.planned_vs_flown_attitude(plan_poses[0], plan_poses[1][:, :3, :3]))
        ax3 = fig.add_subplot(grid[2])
        ax3.plot(log.t, att, color="tab:purple")
        ax3.set_xlabel("time [s]"), ax3.set_ylabel("planned vs flown attitude [deg]")
        ax3.set_title(f"attitude error mean {att.mean():.2f} deg, max {att.max():.2f} deg")
        ax3.grid(alpha=0.3)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.12, top=0.9)
    return fig
