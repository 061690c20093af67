"""Flown evaluation at an agility setting, and the speed sweep (issue 19, item 3).

:func:`fly_courses` plans ``n`` held-out random courses of 2-6 waypoints with a generator at an
agility on a flight regime's courses (``se3gym.envs.units.REGIMES``: its planning length unit, legs,
bends and pass-through speed scaled to the agility; speeds x agility, durations / agility), as
``se3gym fly --regime`` does (the regime's planning, exact-pose refinement or thrust-aligned, its
waypoint attitude and its reference, the plan or its poly4d fit; each may be chosen), and flies them
all at once in
a :class:`quad_sim.BatchSimulator` under a physics preset (each course its own seeded generator).
Per model it reports what a user who planned an SE(3) motion gets: crash rate, tracking RMS and
max, rotor saturation share, the plan's thrust-axis misalignment (angle between the planned body z
and the thrust direction the translation needs, m (a + g e3)), the planned-vs-flown attitude error,
course time and mean flown speed. :func:`speed_sweep` repeats that across agility settings for
several models, for a table and a PNG.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["AGILE_SEED", "SWEEP_KEYS", "fly_courses", "speed_sweep", "sweep_markdown", "sweep_plot"]

#: Course seeds of the agile flights (``random_course(2 + i % 5, seed=AGILE_SEED + i)``); no
#: training draw uses them.
AGILE_SEED = 91_000
#: The aggregate figures of :func:`fly_courses`, in table order.
SWEEP_KEYS = ("crash_rate", "rms_tracking_error_mean", "max_tracking_error_max", "saturation_share_mean",
              "align_deg_mean", "attitude_error_deg_mean", "course_time_mean", "mean_speed_mean")


def fly_courses(gen, agility: float, n_courses: int = 50, *, physics: str = "ideal", seed: int = AGILE_SEED,
                quad=None, threads: int | None = None, regime="agile", smooth: bool | None = None,
                aligned: bool | None = None, waypoint_attitude: str | None = None) -> dict:
    """Plan and fly ``n_courses`` held-out courses at ``agility`` (module docstring); returns the
    aggregate figures (:data:`SWEEP_KEYS`) and ``courses`` (one dict per course).

    ``regime`` (``se3gym.envs.units.REGIMES``) gives the planning length unit, the courses' legs and
    the pass-through speed (scaled to ``agility``); ``"agile"``: 0.25 m, legs 0.35-0.6 m, 0.15 m/s x
    agility); ``smooth`` flies each plan's poly4d fit (``CoursePlan.reference(smooth=True)``; None: the
    regime's choice); ``aligned`` plans with :class:`finetune.aligned.AlignedPlanner` instead of the
    exact-pose refinement (``fallbacks`` in the result: its problems that got the refined plan; None:
    the regime's choice);
    ``waypoint_attitude`` how the intermediate waypoints are passed (``se3gym.envs.course.pass_through``;
    None: the regime's)."""
    import torch

    import quad_sim
    from quad_sim.batch import BatchSimulator
    from quad_sim.flatness import flat_to_state
    from se3gym.envs.segment import _angle_between
    from se3gym.envs.synthesis import plan_course
    from se3gym.envs.units import regime as get_regime

    if not isinstance(n_courses, int) or n_courses < 1:
        raise ValueError(f"n_courses must be an int >= 1, got {n_courses!r}")
    quad = quad_sim.Quadrotor.crazyflie() if quad is None else quad
    reg = regime if not isinstance(regime, str) else get_regime(regime)
    units, pass_speed = reg.units(agility), reg.pass_speed_at(agility)
    smooth = reg.smooth if smooth is None else bool(smooth)
    waypoint_attitude = reg.waypoint_attitude if waypoint_attitude is None else waypoint_attitude
    aligned = reg.align if aligned is None else bool(aligned)
    W = units.metric(quad.params.mass, quad.params.inertia)
    gen.eval()
    if aligned:
        from finetune.aligned import AlignedPlanner

        planner = AlignedPlanner(gen, quad.params, units)
    else:
        planner = lambda bd, W_: gen.plan(bd, W_, refine=True, warn=False)  # noqa: E731
    plans, refs, poses, infeasible = [], [], [], []
    with torch.no_grad():
        for i in range(n_courses):
            course = reg.course(2 + i % 5, seed=seed + i)
            plan = plan_course(course, planner, W, units, pass_speed=pass_speed, waypoint_attitude=waypoint_attitude)
            try:
                ref = plan.reference(dt=0.01, smooth=smooth)
            except ValueError:  # a plan the quadrotor cannot follow (heading undefined): a crash
                ref = None
            plans.append(plan)
            refs.append(ref)
            poses.append(plan.planned_poses(dt=0.01) if ref is not None else None)
            infeasible.append(ref is None)
    b = BatchSimulator(n_courses, quad, controller_config=quad_sim.controller_config(physics),
                       disturbance=quad_sim.preset(physics), threads=threads)
    for i, ref in enumerate(refs):
        if ref is not None:
            b.reset_to_reference(i, ref, rng=np.random.default_rng(seed + i))
    logs = b.fly(refs, errors="return")
    out = []
    p = quad.params
    for i, (plan, ref, pp, log) in enumerate(zip(plans, refs, poses, logs)):
        rec = {"waypoints": 2 + i % 5, "course_time": plan.total_time}
        if ref is None or isinstance(log, Exception) or log is None or len(log) == 0:
            rec.update(crashed=True, crash_reason="infeasible plan" if ref is None else str(log), rms_tracking_error=math.nan,
                       max_tracking_error=math.nan, saturation_share=math.nan, align_deg=math.nan,
                       attitude_error_deg=math.nan, mean_speed=math.nan)
            out.append(rec)
            continue
        t_plan, g_plan = pp
        with np.errstate(divide="ignore", invalid="ignore"):
            fs = flat_to_state(ref.x_ddot, ref.x_dddot, ref.x_ddddot, ref.yaw, ref.yaw_dot, ref.yaw_ddot, p.mass,
                               p.inertia)
        R_plan = g_plan[:, :3, :3]
        if len(R_plan) != len(ref):  # (the same grid for the plan's reference; the poly4d fit's differs)
            j = np.clip(np.searchsorted(t_plan, ref.t - ref.t[0]), 0, len(R_plan) - 1)
            R_plan = R_plan[j]
        align = np.degrees(_angle_between(R_plan[:, :, 2], fs.force))
        att = np.degrees(log.planned_vs_flown_attitude(t_plan + float(ref.t[0]), g_plan[:, :3, :3]))
        steps = np.linalg.norm(np.diff(log.position, axis=0), axis=1)
        rec.update(crashed=bool(log.crashed), crash_reason=log.crash_reason, rms_tracking_error=float(log.rms_position_error),
                   max_tracking_error=float(log.max_position_error), saturation_share=float(log.saturation_share),
                   align_deg=float(np.nanmean(align)), attitude_error_deg=float(att.mean()),
                   mean_speed=float(steps.sum() / max(log.duration, 1e-9)))
        out.append(rec)
    col = lambda k: np.array([r[k] for r in out], dtype=float)  # noqa: E731
    ok = ~col("crashed").astype(bool)
    flown = lambda k, f: float(f(col(k)[ok])) if ok.any() else math.nan  # noqa: E731
    return {"agility": float(agility), "regime": reg.name, "smooth": smooth, "physics": physics, "courses": n_courses,
            "crash_rate": float(np.mean(~ok)),
            "rms_tracking_error_mean": flown("rms_tracking_error", np.mean),
            "max_tracking_error_max": flown("max_tracking_error", np.max),
            "saturation_share_mean": flown("saturation_share", np.mean),
            "align_deg_mean": flown("align_deg", np.mean),
            "attitude_error_deg_mean": flown("attitude_error_deg", np.mean),
            "course_time_mean": float(np.mean(col("course_time"))),
            "mean_speed_mean": flown("mean_speed", np.mean),
            "infeasible_plans": int(sum(infeasible)), "aligned": bool(aligned), "waypoint_attitude": waypoint_attitude,
            "fallbacks": int(planner.fallbacks) if aligned else 0, "courses_detail": out}


def speed_sweep(models: dict, agilities, n_courses: int = 50, *, physics: str = "ideal", log=print,
                regime: str = "agile", aligned: tuple = (), waypoint_attitude: str | None = None) -> dict:
    """:func:`fly_courses` for every model (name -> Generator) at every agility (on ``regime``'s
    courses, waypoints passed as ``waypoint_attitude`` says); {name: [results]}; the models named in
    ``aligned`` also with thrust-aligned plans (``"NAME, aligned"``)."""
    out = {}
    runs = [(name, gen, False) for name, gen in models.items()] + \
        [(f"{name}, aligned", models[name], True) for name in aligned if name in models]
    for name, gen, al in runs:
        out[name] = []
        for a in agilities:
            r = fly_courses(gen, float(a), n_courses, physics=physics, regime=regime, aligned=al,
                            waypoint_attitude=waypoint_attitude)
            r.pop("courses_detail")
            out[name].append(r)
            log(f"{name} agility {a:g}: crash rate {r['crash_rate']:.2f}, rms {1e3 * r['rms_tracking_error_mean']:.1f} mm, "
                f"speed {r['mean_speed_mean']:.2f} m/s")
    return out


def sweep_markdown(sweep: dict) -> str:
    from se3gym.results import markdown_table

    rows = []
    for name, res in sweep.items():
        for r in res:
            rows.append([name, r["agility"], r["mean_speed_mean"], r["crash_rate"], 1e3 * r["rms_tracking_error_mean"],
                         1e3 * r["max_tracking_error_max"], r["saturation_share_mean"], r["align_deg_mean"],
                         r["attitude_error_deg_mean"], r["course_time_mean"]])
    return markdown_table(["model", "agility", "mean speed m/s", "crash rate", "RMS mm", "max mm", "sat share",
                           "align deg", "att err deg", "course s"], rows)


def sweep_plot(sweep: dict, path) -> str:
    """The sweep as a PNG: crash rate, tracking RMS, planned-vs-flown attitude error and saturation
    against the agility setting, one line per model (mean flown speed on the top axis)."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    panels = (("crash_rate", "crash rate", 1.0), ("rms_tracking_error_mean", "tracking RMS [mm]", 1e3),
              ("attitude_error_deg_mean", "planned vs flown attitude [deg]", 1.0),
              ("saturation_share_mean", "rotor saturation share", 1.0))
    for ax, (key, label, scale) in zip(axes, panels):
        for name, res in sweep.items():
            ax.plot([r["agility"] for r in res], [scale * r[key] for r in res], "o-", ms=3, label=name)
        ax.set_xlabel("agility (planning time unit 1/agility)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if key == "rms_tracking_error_mean":
            ax.set_yscale("log")
    first = next(iter(sweep.values()))
    top = axes[0].secondary_xaxis("top")
    top.set_xticks([r["agility"] for r in first], [f"{r['mean_speed_mean']:.2g}" for r in first], fontsize=7)
    top.set_xlabel(f"mean speed [m/s] ({next(iter(sweep))})", fontsize=8)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
