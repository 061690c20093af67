"""Held-out evaluation of a generator, and the reference-optimizer comparison.

:func:`evaluate_plans` measures, per problem, what the model card and the benchmark report: raw and
refined terminal pose error ``|log(gT^-1 g_hat_T)|_W^2`` (Magnus-4, ``n_steps``), refinement
iterations, dynamic violation ``c_dyn`` (50 points, :meth:`Limits.violation`), energy ``J_3``,
duration, objective ``J_3 + alpha_t T`` (alpha_t = 50, the reference optimizer's default), EL
residual RMS, finiteness and ``T <= T_max``. :func:`reference` solves the same problems with
:func:`se3gym.solvers.optimize` (one at a time; seconds to minutes each on a CPU).
"""
from __future__ import annotations

import time
from pathlib import Path

import torch
from torch import Tensor

from se3gym.generator.data import FAMILIES, PHASES, ProblemSet
from se3gym.trajectory import pose_error

ALPHA_T = 50.0


def evaluate_plans(gen, ps: ProblemSet, *, n_steps: int = 64, batch: int = 512, el_points: int = 50) -> dict[str, Tensor]:
    """Per-problem figures (float64 tensors of length N) of ``gen`` on ``ps`` (see module docstring)."""
    out: dict[str, list[Tensor]] = {}
    lim = gen.cfg.limits
    for i in range(0, len(ps), batch):
        sub = ps[slice(i, i + batch)]
        bd = sub.boundary()
        poly_raw, info = gen.plan(bd, sub.W, return_info=True, warn=False)
        poly, info_r = gen.plan(bd, sub.W, refine=True, return_info=True, warn=False)
        tau = torch.arange(1, 51, dtype=poly.dtype) / 50
        with torch.no_grad():
            rows = {
                "pose_raw": pose_error(poly_raw.end_pose(n_steps), bd.relative(), sub.W),
                "pose_refined": pose_error(poly.end_pose(n_steps), bd.relative(), sub.W),
                "pose_refined_fine": pose_error(poly.end_pose(8 * n_steps), bd.relative(), sub.W),
                "iterations": info_r.iterations.to(poly.dtype),
                "dyn": lim.violation([poly_raw.twist(tau=tau, order=k) for k in range(min(gen.s - 1, 2))]),
                "energy": poly_raw.energy(sub.W, gen.s),
                "T": poly_raw.T,
                "finite": (torch.isfinite(poly_raw.normalized).all(-1).all(-1) & torch.isfinite(poly_raw.T)).to(poly.dtype),
                "within_T_max": ((poly_raw.T > 0) & (poly_raw.T <= lim.T_max)).to(poly.dtype),
                "energy_refined": poly.energy(sub.W, gen.s),
                "dyn_refined": lim.violation([poly.twist(tau=tau, order=k) for k in range(min(gen.s - 1, 2))]),
                "ood": info.ood.to(poly.dtype),
            }
            taus = torch.arange(1, el_points + 1, dtype=poly.dtype) / el_points
            E = poly_raw.el_residual(sub.W, gen.s, tau=taus)
            rows["el_rms"] = torch.sqrt(((E @ sub.W) * E).sum(-1).mean(-1))
        rows["objective"] = rows["energy"] + ALPHA_T * rows["T"]
        rows["objective_refined"] = rows["energy_refined"] + ALPHA_T * rows["T"]
        for k, v in rows.items():
            out.setdefault(k, []).append(v.detach().to(torch.float64))
    return {k: torch.cat(v) for k, v in out.items()}


def summarize(figs: dict[str, Tensor], ps: ProblemSet) -> dict:
    """Means overall, per family and per phase (floats)."""
    def means(mask: Tensor) -> dict:
        return {k: float(v[mask].mean()) for k, v in figs.items()} | {"n": int(mask.sum())}

    every = torch.ones(len(ps), dtype=torch.bool)
    res = {"all": means(every) | {"pose_raw_max": float(figs["pose_raw"].max()),
                                   "pose_refined_max": float(figs["pose_refined"].max())}}
    res["family"] = {f: means(ps.family == i) for i, f in enumerate(FAMILIES) if bool((ps.family == i).any())}
    res["phase"] = {p: means(ps.phase == i) for i, p in enumerate(PHASES) if bool((ps.phase == i).any())}
    return res


def reference(ps: ProblemSet, *, max_iter: int = 100, log=None) -> dict[str, Tensor]:
    """Solve each problem with the reference optimizer (free T, alpha_t = 50, default limits).

    Returns:
        dict of (N,) float64: ``objective``, ``energy``, ``T``, ``success``, ``time_s``, ``pose``.
    """
    from se3gym.solvers import Limits, optimize

    rows = {k: [] for k in ("objective", "energy", "T", "success", "time_s", "pose", "dyn")}
    for i in range(len(ps)):
        sub = ps[i]
        t0 = time.perf_counter()
        _, reps = optimize(sub.boundary(), sub.W.to(torch.float64), limits=Limits(), alpha_t=ALPHA_T, max_iter=max_iter)
        rep = reps[0]
        dt = time.perf_counter() - t0
        for k, v in (("objective", rep.energy + ALPHA_T * rep.T), ("energy", rep.energy), ("T", rep.T),
                     ("success", float(rep.success)), ("time_s", dt), ("pose", rep.pose_error), ("dyn", rep.dyn_violation)):
            rows[k].append(float(v))
        if log is not None:
            log(f"reference {i + 1}/{len(ps)}: {sub.family_names[0]} {sub.phase_names[0]} objective "
                f"{rows['objective'][-1]:.4g} ({rep.reason}, {dt:.1f} s)")
    return {k: torch.tensor(v, dtype=torch.float64) for k, v in rows.items()}


def reference_subset(ps: ProblemSet, per_cell: int = 1) -> Tensor:
    """Indices of the first ``per_cell`` unperturbed, forward problems of every (family, phase)."""
    idx = []
    base = (~ps.perturbed) & (~ps.reversed)
    for f in range(len(FAMILIES)):
        for p in range(len(PHASES)):
            cand = (base & (ps.family == f) & (ps.phase == p)).nonzero().squeeze(-1)
            idx.extend(cand[:per_cell].tolist())
    return torch.tensor(idx, dtype=torch.int64)


def main(argv: list[str] | None = None) -> int:
    """``python -m se3gym.generator.evaluate``: the model card's held-out figures as JSON."""
    import argparse
    import json

    from se3gym.generator import Generator
    from se3gym.generator.data_io import load_dataset, read_meta

    p = argparse.ArgumentParser(prog="python -m se3gym.generator.evaluate", description=main.__doc__)
    p.add_argument("--checkpoint", default=None, help="generator checkpoint (default: the shipped one)")
    p.add_argument("--data", required=True, help="dataset folder (se3gym data); its test split is used")
    p.add_argument("--reference-per-cell", type=int, default=0,
                   help="also solve this many problems per (family, phase) with the reference optimizer")
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # before the work: a missing folder lost the results
    torch.set_num_threads(args.threads)
    gen = Generator.pretrained() if args.checkpoint is None else Generator.load(args.checkpoint)
    ps = load_dataset(args.data, "test")
    ps32 = type(ps)(**{k: (v.float() if v is not None and v.is_floating_point() else v) for k, v in ps.tensors().items()})
    figs = evaluate_plans(gen, ps32)
    meta = read_meta(args.data)
    res = {"checkpoint": args.checkpoint or "assets/generator.pt", "n": len(ps),
           "data": {k: meta[k] for k in ("seed", "n", "version", "config_fingerprint")}, "summary": summarize(figs, ps)}
    if args.reference_per_cell:
        idx = reference_subset(ps, args.reference_per_cell)
        ref = reference(ps[idx], log=print)
        ratio = figs["objective"][idx] / ref["objective"]
        res["reference"] = {"cells": [f"{ps.family_names[i]}/{ps.phase_names[i]}" for i in idx.tolist()],
                            "reference_objective": ref["objective"].tolist(), "success": ref["success"].tolist(),
                            "generator_objective": figs["objective"][idx].tolist(), "ratio": ratio.tolist(),
                            "ratio_median": float(ratio.median()), "ratio_mean": float(ratio.mean()),
                            "reference_T": ref["T"].tolist(), "generator_T": figs["T"][idx].tolist(),
                            "reference_time_s": ref["time_s"].tolist()}
    with open(args.out, "w") as fh:
        json.dump(res, fh, indent=1)
    print(json.dumps(res["summary"]["all"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
