"""Evaluation of the fine-tuning stages: pretrained vs stage 1 vs stage 2 (project issue 7, item 4).

Two parts, both measured, nothing assumed:

1. **Problems** — held-out quadrotor problems (:func:`finetune.data.sample_quad_problems` with a
   seed no training step uses), raw network plans (no refinement): mean and max thrust-alignment
   angle [deg], the violation rate of each quadrotor constraint (share of problems whose penalty is
   positive at some collocation point; for the alignment, whose mean angle exceeds
   ``align_tol_deg``), the terminal pose error ``|log(gT^-1 g_hat_T)|_W^2`` and the energy J_3
   (planning units), the duration.
2. **Flights** — ``se3gym.envs.course.random_course`` courses of 2..6 waypoints (held-out seeds),
   planned as ``se3gym fly`` does (``plan_course`` with exact-pose refinement, ``W_quad`` in
   planning units) and flown in ``quad_sim.fly``: tracking RMS [m], crash rate, thrust-saturation
   share.

Results go to ``OUT_DIR/STEM.{md,json}`` (``finetune``, or ``finetune_sprint`` for the sprint chain) when ``out_dir`` is given (``se3gym.bench.common.write_results``).
"""
from __future__ import annotations

import math

import time
from pathlib import Path

import numpy as np
import torch

from finetune.data import QuadDataConfig, sample_quad_problems
from finetune.penalties import QuadLimits
from finetune.stage2 import stage2_terms
from se3gym.envs.units import PlanningUnits
from se3gym.generator.model import Generator
from se3gym.trajectory import pose_error

#: Seed of the held-out problems (training draws use seeds ``seed * 1000003 + step``; validation 10000019 + seed).
HELD_OUT_SEED = 777_000_001
#: Course seeds of the flights (``random_course(K, seed=COURSE_SEED + K)``).
COURSE_SEED = 90_000


#: The quadrotor terms that are bounds (their violation rates are reported).
LIMIT_TERMS = ("rate", "tilt", "thrust", "moment", "rotor")


@torch.no_grad()
def problem_metrics(gen: Generator, problems, limits: QuadLimits, units: PlanningUnits,
                    points: int = 32, align_tol_deg: float = 2.0) -> dict[str, float]:
    """Metrics of part 1 (module docstring) of ``gen`` on ``problems`` (:class:`QuadProblems`)."""
    gen.eval()
    bd, W = problems.boundary(), problems.W
    plan, _ = gen(bd, W)
    terms = stage2_terms(plan, problems, limits, units, points)
    out = {"align_deg_mean": float(terms["align_deg"].mean()), "align_deg_max": float(terms["align_deg"].max()),
           "violation_rate_align": float((terms["align_deg"] > align_tol_deg).double().mean())}
    for k in LIMIT_TERMS:
        out[f"violation_rate_{k}"] = float((terms[k] > 0).double().mean())
    # the body-rate alignment is a target, not a bound: the RMS mismatch [rad/s]
    out["rate_mismatch_rms"] = float((terms["align_rate"].mean() ** 0.5) * limits.omega_max)
    out["pose_error_mean"] = float(pose_error(plan.end_pose(gen.cfg.n_steps), bd.relative(), W).mean())
    out["energy_mean"] = float(plan.energy(W, gen.s).mean())
    out["T_mean"] = float(plan.T.mean())
    out["finite"] = float(torch.isfinite(plan.normalized).all(-1).all(-1).double().mean())
    return out


def flight_metrics(gen: Generator, waypoints: list[int], quad=None, units: PlanningUnits | None = None,
                   seed: int = COURSE_SEED) -> dict:
    """Metrics of part 2 of ``gen``: one course per entry of ``waypoints`` (K waypoints, seed + K + i)."""
    import quad_sim
    from se3gym.envs.course import random_course
    from se3gym.envs.synthesis import plan_course

    quad = quad or quad_sim.Quadrotor.crazyflie()
    units = units or PlanningUnits()
    W = units.metric(quad.params.mass, quad.params.inertia)
    gen.eval()
    flights = []
    for i, K in enumerate(waypoints):
        course = random_course(K, seed=seed + K + 100 * i)
        plan = plan_course(course, lambda bd, W_: gen.plan(bd, W_, refine=True, warn=False), W, units)
        log = quad_sim.fly(plan.reference(dt=0.01), quad)
        flights.append({"waypoints": K, "rms_tracking_error": float(log.rms_position_error),
                        "max_tracking_error": float(log.max_position_error), "crashed": bool(log.crashed),
                        "saturation_share": float(log.saturation_share), "total_time": float(plan.total_time)})
    rms = [f["rms_tracking_error"] for f in flights]
    return {"courses": len(flights), "rms_tracking_error_mean": float(np.mean(rms)),
            "rms_tracking_error_max": float(np.max(rms)),
            "crash_rate": float(np.mean([f["crashed"] for f in flights])),
            "saturation_share_mean": float(np.mean([f["saturation_share"] for f in flights])),
            "flights": flights}


def evaluate_checkpoints(paths: dict[str, str | Path], n_problems: int = 256, waypoints=(2, 3, 4, 5, 6),
                         data: QuadDataConfig | None = None, out_dir: str | Path | None = None,
                         limits: QuadLimits | None = None, log=print, *, agile_courses: int = 0,
                         agility: float | None = None, sweep=(), sweep_courses: int = 50, physics: str = "ideal",
                         regime: str = "agile", stem: str = "finetune", aligned: bool = False,
                         waypoint_attitude: str | None = None) -> dict:
    """Evaluate each checkpoint of ``paths`` (name -> file); write ``STEM.{md,json}`` (and with
    a ``sweep``, ``STEM_sweep.png``) under ``out_dir`` (None: do not write). Returns the payload.

    ``agile_courses`` held-out courses flown at ``agility`` (None: the regime's) and the speed ``sweep`` over agility
    settings (``sweep_courses`` courses each) are :mod:`finetune.agile`'s, under ``physics``, on the
    courses and planning units of ``regime`` (``se3gym.envs.units.REGIMES``); ``aligned`` adds the
    agile flights of the pretrained model and stage 2 planned by :class:`finetune.aligned.AlignedPlanner`
    (rows ``"pretrained, aligned"`` and ``"stage2, aligned"``, with ideal physics also
    ``"stage2, aligned (realistic)"``) and stage 2 so in the sweep; every course's
    waypoints are passed as ``waypoint_attitude`` says (None: the regime's)."""
    import quad_sim
    from se3gym.results import machine_info

    if aligned and not agile_courses:
        raise ValueError("aligned flights need agile courses (agile_courses >= 1, --agile-courses)")
    quad = quad_sim.Quadrotor.crazyflie()
    lim = limits or QuadLimits.from_params(quad.params)
    data = data or QuadDataConfig()
    units = data.units
    models = {name: Generator.load(p).double() for name, p in paths.items()}
    glim = next(iter(models.values())).cfg.limits
    problems = sample_quad_problems(n_problems, quad.params, data, seed=HELD_OUT_SEED, dtype=torch.float64,
                                    gen_limits=glim)
    results = {}
    for name, gen in models.items():
        t0 = time.perf_counter()
        res = {"checkpoint": str(paths[name]), "problems": problem_metrics(gen, problems, lim, units)}
        if waypoints:
            res["flight"] = flight_metrics(gen, list(waypoints), quad, units)
        res["wall_s"] = time.perf_counter() - t0
        results[name] = res
        log(f"{name}: align {res['problems']['align_deg_mean']:.3g} deg"
            + (f", rms {1e3 * res['flight']['rms_tracking_error_mean']:.1f} mm, crash rate "
               f"{res['flight']['crash_rate']:.2f}" if waypoints else ""))
    payload = {"stem": stem, "regime": regime, "n_problems": n_problems, "held_out_seed": HELD_OUT_SEED,
               "waypoints": list(waypoints),
               "data": {"agility": units.agility, "length_unit": units.length, "v_max": data.v_max,
                        "a_max": data.a_max},
               "limits": lim.as_dict(), "results": results, "targets": targets(results), "machine": machine_info()}
    if agile_courses or sweep:
        from finetune.agile import AGILE_SEED, fly_courses, speed_sweep, sweep_plot

        from se3gym.envs.units import regime as get_regime

        waypoint_attitude = waypoint_attitude or get_regime(regime).waypoint_attitude
        agility = get_regime(regime).agility if agility is None else agility
        payload["agile"] = {"agility": agility, "regime": regime, "physics": physics, "courses": agile_courses,
                            "seed": AGILE_SEED, "waypoint_attitude": waypoint_attitude, "results": {}}
        fly = lambda gen, **kw: fly_courses(gen, agility, agile_courses, regime=regime,  # noqa: E731
                                            waypoint_attitude=waypoint_attitude, **kw)
        for name, gen in models.items():
            if agile_courses:
                r = fly(gen, physics=physics, aligned=False)
                payload["agile"]["results"][name] = r
                log(f"{name} at agility {agility:g}: crash rate {r['crash_rate']:.2f}, rms "
                    f"{1e3 * r['rms_tracking_error_mean']:.1f} mm, attitude error {r['attitude_error_deg_mean']:.2f} deg")
        if agile_courses and "stage2" in models and physics == "ideal":  # the targets' model in the lab world too
            r = fly(models["stage2"], physics="realistic", aligned=False)
            payload["agile"]["results"]["stage2 (realistic)"] = r
            log(f"stage2 at agility {agility:g}, realistic physics: crash rate {r['crash_rate']:.2f}, rms "
                f"{1e3 * r['rms_tracking_error_mean']:.1f} mm")
        for name in ("pretrained", "stage2") if aligned else ():
            if name in models:
                r = fly(models[name], physics=physics, aligned=True)
                payload["agile"]["results"][f"{name}, aligned"] = r
                log(f"{name}, thrust-aligned plans, at agility {agility:g}: crash rate {r['crash_rate']:.2f}, "
                    f"attitude error {r['attitude_error_deg_mean']:.2f} deg, saturation {100 * r['saturation_share_mean']:.2f} %")
        if aligned and "stage2" in models and physics == "ideal":  # and so in the lab world
            r = fly(models["stage2"], physics="realistic", aligned=True)
            payload["agile"]["results"]["stage2, aligned (realistic)"] = r
            log(f"stage2, thrust-aligned plans, realistic physics: crash rate {r['crash_rate']:.2f}, rms "
                f"{1e3 * r['rms_tracking_error_mean']:.1f} mm")
        payload["agile"]["targets"] = agile_targets(payload["agile"]["results"])
        if sweep:
            payload["sweep"] = {"agility": list(sweep), "courses": sweep_courses, "physics": physics,
                                "results": speed_sweep(models, sweep, sweep_courses, physics=physics, log=log,
                                                       regime=regime, aligned=("stage2",) if aligned else (),
                                                       waypoint_attitude=waypoint_attitude)}
            if agile_courses:  # stage 2's flights against the pretrained sweep, both under `physics`
                payload["agile"]["targets"].update(same_speed_targets(payload["agile"]["results"],
                                                                      payload["sweep"]["results"]))
    if out_dir is not None:
        from se3gym.results import write_results

        if "sweep" in payload:
            payload["sweep"]["png"] = sweep_plot(payload["sweep"]["results"], Path(out_dir) / f"{stem}_sweep.png")
        write_results(Path(out_dir), stem, payload, markdown(payload))
    return payload


_PASSED = {"level": "level (`--waypoint-attitude level`)",
           "thrust": "tilted into the turn (`--waypoint-attitude thrust`)"}


def agile_targets(res: dict) -> dict:
    """Issue 19's targets at the agile setting, where stage 2 (and the pretrained model) were flown:
    no crash, saturation <= 1 %, tracking RMS <= 2 cm, attitude error >= 5x below the pretrained
    model's, at a mean course speed >= 1.5 m/s (None where not measurable)."""
    s2, p0 = res.get("stage2"), res.get("pretrained")
    if not s2:
        return {}
    out = _stage2_targets(s2, p0)
    a2, a0 = res.get("stage2, aligned"), res.get("pretrained, aligned")
    if a2:  # stage 2 with thrust-aligned plans, against the pretrained model as flown by default and aligned
        out.update({f"aligned_{k}": v for k, v in _stage2_targets(a2, p0).items()})
        if a0:
            out["aligned_vs_pretrained_aligned_ratio"] = (a0["attitude_error_deg_mean"]
                                                          / max(a2["attitude_error_deg_mean"], 1e-12))
    return out


def at_speed(results: list[dict], speed: float, key: str = "attitude_error_deg_mean") -> float:
    """``key`` of a model's sweep ``results`` (one :func:`finetune.agile.fly_courses` result per agility)
    at mean flown speed ``speed`` [m/s], linear between the two sweep points around it; NaN outside the
    flown speeds (points where every course crashed have no speed and do not count)."""
    pts = sorted((r["mean_speed_mean"], r[key]) for r in results
                 if math.isfinite(r["mean_speed_mean"]) and math.isfinite(r[key]))
    if not pts or not math.isfinite(speed) or not pts[0][0] <= speed <= pts[-1][0]:
        return math.nan
    v, y = zip(*pts)
    return float(np.interp(speed, v, y))


def same_speed_targets(res: dict, sweep: dict) -> dict:
    """The attitude-error target with the durations taken out: stage 2's attitude error (refined, and
    thrust-aligned where flown) against the pretrained model's at stage 2's own mean course speed, the
    pretrained figure read off its speed sweep (:func:`at_speed`); stage 2's longer plans fly slower at
    one agility setting, so the ratio at one setting counts some of the gain that the durations buy."""
    out, p0 = {}, sweep.get("pretrained")
    if not p0:
        return out
    for name, prefix in (("stage2", ""), ("stage2, aligned", "aligned_")):
        r = res.get(name)
        if not r:
            continue
        ref = at_speed(p0, r["mean_speed_mean"])  # (NaN where not measurable: every course crashed, or too fast)
        ratio = ref / max(r["attitude_error_deg_mean"], 1e-12) if math.isfinite(ref) else math.nan
        out[f"{prefix}pretrained_attitude_error_at_same_speed"] = ref
        out[f"{prefix}attitude_error_ratio_same_speed"] = ratio
        out[f"{prefix}attitude_error_5x_lower_same_speed"] = bool(ratio >= 5.0)
    return out


def _stage2_targets(s2: dict, p0: dict | None) -> dict:
    """:func:`agile_targets` of one stage-2 flight result ``s2`` against the pretrained one ``p0``."""
    out = {"mean_speed_ge_1_5": bool(s2["mean_speed_mean"] >= 1.5), "stage2_no_crash": s2["crash_rate"] == 0.0,
           "stage2_saturation_le_1pct": bool(s2["saturation_share_mean"] <= 0.01),
           "stage2_rms_le_2cm": bool(s2["rms_tracking_error_mean"] <= 0.02)}
    if p0:
        out["attitude_error_ratio"] = p0["attitude_error_deg_mean"] / max(s2["attitude_error_deg_mean"], 1e-12)
        out["attitude_error_5x_lower"] = bool(out["attitude_error_ratio"] >= 5.0)
    return out


def targets(results: dict) -> dict:
    """The issue's targets, checked where both models were evaluated (None where not measurable)."""
    out = {}
    if "pretrained" in results and "stage2" in results:
        a0 = results["pretrained"]["problems"]["align_deg_mean"]
        a2 = results["stage2"]["problems"]["align_deg_mean"]
        out["align_reduction"] = a0 / max(a2, 1e-12)
        out["align_reduction_ge_5x"] = bool(a0 >= 5.0 * a2)
    fl = results.get("stage2", {}).get("flight")
    if fl:
        out["stage2_no_crash"] = fl["crash_rate"] == 0.0
        out["stage2_rms_le_5cm"] = bool(fl["rms_tracking_error_max"] <= 0.05)
    return out


def _problems_line(payload: dict) -> str:
    """Where the held-out problems come from and which limits count as violations."""
    d, lim = payload.get("data"), payload["limits"]
    head = "" if d is None else (f"Problems drawn at agility {d['agility']:.3g} (planning units {d['length_unit']:g} m and "
                                 f"{1 / d['agility']:.3g} s; end speeds <= {d['v_max']:.3g} m/s, accelerations <= "
                                 f"{d['a_max']:.3g} m/s^2). ")
    mg = lim["mass"] * lim["gravity"]
    return head + (f"Limits: body rate <= {lim['omega_max']:.3g} rad/s, tilt <= {math.degrees(lim['tilt_max']):.3g} deg, "
                   f"collective thrust in [{lim['thrust_min'] / mg:.2f}, {lim['thrust_max'] / mg:.2f}] m g, moments <= "
                   + ", ".join(f"{1e3 * m:.3g}" for m in lim["moment_max"]) + " mN m"
                   + (f", each rotor's thrust in [{1e3 * lim['rotor_min']:.3g}, {1e3 * lim['rotor_max']:.3g}] mN."
                      if lim.get("mixer_inv") is not None else "."))


def markdown(payload: dict) -> str:
    """The Markdown report of :func:`evaluate_checkpoints`'s payload."""
    from se3gym.results import markdown_table

    res = payload["results"]
    names = list(res)
    keys = ["align_deg_mean", "align_deg_max", "violation_rate_align", "rate_mismatch_rms"] \
        + [f"violation_rate_{k}" for k in LIMIT_TERMS] + ["pose_error_mean", "energy_mean", "T_mean"]
    regime, stem = payload.get("regime", "agile"), payload.get("stem", "finetune")
    title = "pretrained vs stage 1 vs stage 2" + ("" if regime == "agile" else f" ({regime} chain)")
    lines = [f"# Quadrotor fine-tuning: {title}", "",
             "Models: " + ", ".join(f"{n} `{Path(r['checkpoint']).name}`" for n, r in res.items()) + ".", "",
             f"Held-out quadrotor problems: {payload['n_problems']} (seed {payload['held_out_seed']}), raw network "
             "plans. Alignment: angle between body z and the desired force m (a + g e3); rate mismatch: RMS of the plan's "
             "body rates (x, y) minus those its translation's jerk asks for [rad/s]. Violation rate: share of "
             "problems over the limit somewhere (alignment: mean angle over 2 deg). Pose error |log(gT^-1 g_hat_T)|_W^2 and energy J_3 in planning units.",
             "", _problems_line(payload), "", markdown_table(["metric"] + names, [[k] + [res[n]["problems"][k] for n in names] for k in keys])]
    if payload["waypoints"]:
        fk = ["rms_tracking_error_mean", "rms_tracking_error_max", "crash_rate", "saturation_share_mean"]
        lines += ["", f"Flights in quad_sim: {len(payload['waypoints'])} random courses with "
                  f"{payload['waypoints']} waypoints, refined plans (as `se3gym fly`); errors in m.", "",
                  markdown_table(["metric"] + names, [[k] + [res[n]["flight"][k] for n in names] for k in fk])]
    if payload["targets"]:
        lines += ["", "Targets (issue 7): " + ", ".join(f"{k} = {v}" for k, v in payload["targets"].items())]
    ag = payload.get("agile")
    if ag and ag["results"]:
        from finetune.agile import SWEEP_KEYS

        an = list(ag["results"])
        from se3gym.envs.units import regime as get_regime

        reg = get_regime(ag.get("regime", "agile"))
        lines += ["", f"## {reg.name.capitalize()} flights (agility {ag['agility']:g}, `{ag['physics']}` physics; "
                  "`realistic` in the columns named so)", "",
                  f"{ag['courses']} held-out random courses of 2-6 waypoints (seeds {ag['seed']}..; legs "
                  f"{reg.leg[0]:g}-{reg.leg[1]:g} m, planning length unit {reg.length_unit:g} m, "
                  f"{reg.pass_speed_at(ag['agility']):.3g} m/s through the waypoints, passed "
                  f"{_PASSED[ag.get('waypoint_attitude', 'level')]}), planned as `se3gym fly --regime {reg.name} "
                  f"--agility {ag['agility']:g} --waypoint-attitude {ag.get('waypoint_attitude', 'level')} --no-align` "
                  "plans them (refined) and flown together in a `BatchSimulator`. "
                  "`align_deg`: angle between the plan's body z and the thrust direction its translation needs; "
                  "`attitude_error_deg`: planned vs flown attitude; errors in m, times in s, speeds in m/s "
                  "(tracking, saturation and attitude over the courses that did not crash)."
                  + (" Columns `, aligned`: the same courses with thrust-aligned plans (`se3gym fly --align`, "
                     "`finetune.aligned`): each plan solved onto the exact pose with its attitude turned to the thrust "
                     "its translation needs; `fallbacks`: its problems that got the refined plan back."
                     if any(", aligned" in n for n in an) else ""), "",
                  markdown_table(["metric"] + an, [[k] + [ag["results"][n].get(k, 0) for n in an]
                                                   for k in SWEEP_KEYS + ("fallbacks",)]), "",
                  "Targets (issue 19, at this setting): " + (", ".join(f"{k} = {v}" for k, v in ag["targets"].items())
                                                             or "-")]
    sw = payload.get("sweep")
    if sw:
        from finetune.agile import sweep_markdown

        lines += ["", f"## Speed sweep (`{sw['physics']}` physics, {sw['courses']} courses per point)", "",
                  "The same measures against the agility setting, from agility 1 to where the models "
                  f"break; `{stem}_sweep.png` plots them.", "", sweep_markdown(sw["results"]), "",
                  f"![speed sweep]({stem}_sweep.png)"]
    return "\n".join(lines)
