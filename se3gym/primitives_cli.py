"""``se3gym primitives``: a motion-primitive library in one batched forward pass (paper,
"Applications": Primitive Generation).

For every metric family x motion phase: one start state (the identity, with the phase's start
twist), one nominal goal (the same relative pose in every cell), and ``--n`` candidates whose
terminal boundary conditions are sampled perturbations of the nominal ones (goal pose ``g exp(delta)``,
terminal twist data). All 5 x 3 x n problems go through the generator in a single forward pass; in
each cell the candidate whose end pose is closest to the nominal goal (metric-weighted
``||log(g_goal^-1 g_hat)||_W^2``) is selected. Written: a PNG grid (rows: families, columns: phases),
a Rerun recording with every primitive, and JSON + Markdown of the selection errors.

The library is planned in the generator's planning units. ``--agility A`` (with ``--length-unit L``,
or ``--regime`` for a flight regime's pair) reports it in SI at that setting
(``se3gym.envs.units.PlanningUnits``: positions x L, durations / A, speeds x L A, accelerations
x L A^2, body rates x A): the same problems, posed for a vehicle that flies them A times faster; the
envelope the generator's limits reach there is printed and written with the results. The selection
error stays the dimensionless planning-unit one.
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np


def build_parser(p: argparse.ArgumentParser) -> None:
    from se3gym.cli import int_range

    p.add_argument("--checkpoint", default="pretrained", help="'pretrained', 'stage1', 'stage2' or a checkpoint path")
    p.add_argument("--n", type=int_range(1, 4096), default=32, help="candidates per (family, phase) cell")
    p.add_argument("--seed", type=int_range(0), default=0, help="seed of the nominal problems and perturbations")
    p.add_argument("--perturb", type=float, default=0.15,
                   help="size of the terminal perturbations: pose std [rad, units] and twist std as a fraction of the limits")
    p.add_argument("--out", type=Path, default=Path("runs/primitives"), help="output folder")
    p.add_argument("--stem", default="primitives", help="file stem of the outputs")
    p.add_argument("--agility", type=float, default=None,
                   help="report the library in SI at this agility (planning time unit 1/agility [s]): durations / "
                        "agility, speeds x agility, accelerations x agility^2, body rates x agility; on the 0.25 m "
                        "unit agility 1 reaches 0.5 m/s, 1 m/s^2, 3 rad/s and 3.5 reaches 1.75 m/s, 12 m/s^2, "
                        "10.5 rad/s (default: planning units)")
    p.add_argument("--length-unit", type=float, default=None,
                   help="planning length unit [m] of --agility (default 0.25, the gentle and agile regimes')")
    p.add_argument("--regime", default=None,
                   help="report the library in SI at a flight regime's agility and length unit "
                        "(se3gym.envs.units.REGIMES: gentle, agile, sprint; --agility overrides its agility)")
    p.add_argument("--no-rrd", action="store_true", help="do not write the Rerun recording")
    p.add_argument("--force", action="store_true", help="replace the outputs in a protected folder (docs/results/)")


def sample_library(n: int, seed: int, perturb: float, dtype=None):
    """Problems of the library: dict of (F, P, n, ...) tensors, F families x P phases x n candidates.

    Returns:
        (problems, nominal_goal (4, 4), families, phases).
    """
    import torch

    from se3gym.generator.data import FAMILIES, PHASES, DataConfig, perturb as perturb_problems, sample_base

    dtype = torch.float64 if dtype is None else dtype
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    if not perturb >= 0:
        raise ValueError(f"perturb must be >= 0, got {perturb}")
    gen = torch.Generator().manual_seed(seed)
    cfg = DataConfig()
    pcfg = dataclasses.replace(cfg, perturb_rotation=perturb, perturb_translation=perturb, perturb_twist=perturb)
    goal = sample_base("W0", "RR", 1, cfg, gen, dtype)["g"][0]
    cells = []
    for fam in FAMILIES:
        row = []
        for ph in PHASES:
            base = sample_base(fam, ph, 1, cfg, gen, dtype)
            base["g"] = goal[None].clone()
            rep = {k: v.expand(n, *v.shape[1:]).clone() for k, v in base.items()}
            cand = perturb_problems(rep, pcfg, gen)
            # only the terminal conditions vary: the start state is the cell's own
            cand["xi0"], cand["dxi0"] = rep["xi0"], rep["dxi0"]
            row.append(cand)
        cells.append(row)
    keys = ("g", "xi0", "xiT", "dxi0", "dxiT", "W")
    stacked = {k: torch.stack([torch.stack([c[k] for c in row]) for row in cells]) for k in keys}
    return stacked, goal, FAMILIES, PHASES


def library_units(agility: float | None, length_unit: float | None, regime_name: str | None):
    """The :class:`se3gym.envs.units.PlanningUnits` the library is reported in, or None (planning
    units): ``regime_name``'s pair, ``agility`` and ``length_unit`` overriding it (length default
    0.25 m); a length unit alone is refused (it needs an agility)."""
    from se3gym.envs.units import PlanningUnits, regime

    if regime_name is None and agility is None:
        if length_unit is not None:
            raise ValueError("--length-unit needs --agility (or --regime): the SI report is at an agility setting")
        return None
    base = regime(regime_name).units() if regime_name is not None else PlanningUnits()  # (0.25 m, agility 1)
    length = base.length if length_unit is None else length_unit
    return PlanningUnits.agile(base.agility if agility is None else agility, length)


def run(args: argparse.Namespace) -> int:
    import torch

    from se3gym.results import markdown_table, write_results
    from se3gym.fly_cli import load_generator
    from se3gym.outputs import check_dir, wrote
    from se3gym.trajectory import Boundary, pose_error

    check_dir(args.out, stems=[args.stem], force=args.force)
    if not args.perturb >= 0:
        raise ValueError(f"--perturb must be >= 0, got {args.perturb}")
    units = library_units(args.agility, args.length_unit, args.regime)
    torch.set_num_threads(1)
    gen = load_generator(args.checkpoint).eval()
    prob, goal, families, phases = sample_library(args.n, args.seed, args.perturb)
    F, P, n = len(families), len(phases), args.n
    I = torch.eye(4, dtype=torch.float64).expand(F, P, n, 4, 4)
    bd = Boundary(I, prob["g"], prob["xi0"], prob["xiT"], prob["dxi0"], prob["dxiT"])
    t0 = time.perf_counter()
    with torch.no_grad():
        poly = gen.plan(bd, prob["W"], refine=False)
        paths = poly.poses(64)  # (F, P, n, 65, 4, 4)
    forward_ms = 1e3 * (time.perf_counter() - t0)
    err = pose_error(paths[..., -1, :, :], goal.expand(F, P, n, 4, 4), prob["W"])  # (F, P, n)
    best = err.argmin(-1)
    T = poly.T
    if units is not None:  # the same library at the agility setting, in SI (m, s)
        paths, goal, T = units.pose_from_planning(paths), units.pose_from_planning(goal), units.time_from_planning(T)
    rows, cells = [], []
    for i, fam in enumerate(families):
        for j, ph in enumerate(phases):
            k = int(best[i, j])
            e = err[i, j]
            rows.append([fam, ph, n, float(e[k]), float(e.median()), float(T[i, j, k])])
            cells.append({"family": fam, "phase": ph, "selected": k, "selected_error": float(e[k]),
                          "median_error": float(e.median()), "selected_T": float(T[i, j, k])})
    table = markdown_table(["family", "phase", "candidates", "selected pose error", "median pose error",
                            "selected T [s]" if units is not None else "selected T [planning time]"], rows)
    setting = "planning units (unit length, unit time)"
    envelope = None
    if units is not None:
        envelope = units.envelope(gen.cfg.limits)
        setting = (f"SI at agility {units.agility:g} on the {units.length:g} m length unit: up to "
                   f"{envelope['speed']:.3g} m/s, {envelope['acceleration']:.3g} m/s^2, {envelope['body_rate']:.3g} rad/s, "
                   f"{envelope['angular_acceleration']:.3g} rad/s^2, segments up to {envelope['segment']:.3g} m and "
                   f"{envelope['T_max']:.3g} s")
    print(f"library in {setting}")
    print(table)
    print(f"\n{F * P * n} primitives in one forward pass + integration: {forward_ms:.1f} ms")
    args.out.mkdir(parents=True, exist_ok=True)
    png = plot_grid(paths.numpy(), best.numpy(), goal.numpy(), families, phases, args.out / f"{args.stem}.png",
                    frame=0.4 * (1.0 if units is None else units.length))
    rrd = None if args.no_rrd else write_rrd(paths.numpy(), best.numpy(), goal.numpy(), families, phases,
                                             args.out / f"{args.stem}.rrd")
    wrote(png, rrd)
    payload = {"checkpoint": args.checkpoint, "n": n, "seed": args.seed, "perturb": args.perturb,
               "units": None if units is None else {"agility": units.agility, "length_unit": units.length,
                                                    "time_unit": units.time, "envelope": envelope},
               "forward_ms": forward_ms, "cells": cells, "png": str(png), "rrd": str(rrd) if rrd else None}
    md = (f"# Motion-primitive library\n\n`se3gym primitives --n {n} --seed {args.seed}` — {F * P * n} primitives "
          f"in one forward pass ({forward_ms:.1f} ms); per cell the candidate closest to the nominal goal. "
          f"Positions and durations in {setting}.\n\n"
          f"{table}\n\n![primitives]({png.name})\n")
    write_results(args.out, args.stem, payload, md)
    return 0


def plot_grid(paths: np.ndarray, best: np.ndarray, goal: np.ndarray, families, phases, path: Path,
              frame: float = 0.4) -> Path:
    """PNG grid: rows families, columns phases; candidates thin, the selected one bold, its body x
    axis drawn ``frame`` long (in the paths' length unit)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    F, P = len(families), len(phases)
    fig = plt.figure(figsize=(3.2 * P, 2.8 * F))
    for i in range(F):
        for j in range(P):
            ax = fig.add_subplot(F, P, i * P + j + 1, projection="3d")
            for k in range(paths.shape[2]):
                ax.plot(*paths[i, j, k, :, :3, 3].T, color="0.7", lw=0.5)
            sel = paths[i, j, best[i, j]]
            ax.plot(*sel[:, :3, 3].T, color="tab:blue", lw=1.8)
            for q in range(0, sel.shape[0], 16):  # body x axes along the selected primitive
                ax.quiver(*sel[q, :3, 3], *(frame * sel[q, :3, 0]), color="tab:red", lw=0.8)
            ax.scatter(*goal[:3, 3], color="k", s=12)
            ax.set_title(f"{families[i]} · {phases[j]}", fontsize=9)
            ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_rrd(paths: np.ndarray, best: np.ndarray, goal: np.ndarray, families, phases, path: Path) -> Path:
    """Rerun recording: every primitive as a line strip under ``primitives/FAMILY/PHASE``."""
    import rerun as rr

    rec = rr.RecordingStream("se3gym_primitives")
    rec.save(str(path))
    rec.log("goal", rr.Points3D([goal[:3, 3]], radii=0.05), static=True)
    for i, fam in enumerate(families):
        for j, ph in enumerate(phases):
            strips = [paths[i, j, k, :, :3, 3] for k in range(paths.shape[2])]
            rec.log(f"primitives/{fam}/{ph}/candidates", rr.LineStrips3D(strips, radii=0.005), static=True)
            rec.log(f"primitives/{fam}/{ph}/selected",
                    rr.LineStrips3D([paths[i, j, best[i, j], :, :3, 3]], radii=0.02), static=True)
    rec.flush()
    return path
