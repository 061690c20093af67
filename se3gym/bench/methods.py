"""``se3gym bench methods``: the paper's benchmark comparison ("Benchmark Comparison", its Table).

Protocol. For each metric family, ``--n`` boundary-value problems (default 30) from the sampler
(independent draws: no perturbed copies or reversals), spread evenly over the phases RR, RM, MM,
seeded by ``--seed``; float64. Methods (``--methods``):

=========  ==========================================================================
ours       the generator's plan (``gen.plan``, no refinement), one problem per call
refine     the same with Gauss-Newton refinement of the terminal pose (``refine=True``)
polish     the energy polish at the network's T, then the pose (``refine="energy"``)
polish-free  the polish of ``J_3 + alpha_t T`` with T free (``refine="optimal"``)
fast       that polish on a 10-step budget (``refine="fast"``)
opt        the reference optimizer :func:`se3gym.solvers.optimize`, T fixed to ours
opt-free   the same with T free (objective ``J_3 + alpha_t T``): the optimal duration
bvp        BVP-Opt (:func:`se3gym.solvers.bvp_opt`), T fixed to ours
pinn       BVP-NN (:func:`se3gym.solvers.bvp_nn`), T fixed to ours
=========  ==========================================================================

The durations of the fixed-T baselines are those the generator chose (the paper's protocol).
Every plan is measured the same way (:func:`figures`): :func:`se3gym.solvers.report.measure`
with ``--n-steps`` Magnus-4 steps and ``--n-points`` collocation points, plus the dimensionless
velocity/acceleration boundary error of :func:`se3gym.generator.losses.boundary_error`; the
optimizer's pose equation and the refinement use the same ``--n-steps`` grid.

Success: ``ours`` — a finite plan with ``T <= T_max``; ``refine`` — refinement converged
(pose error <= its tolerance); solvers — their own ``SolveReport.success``.
Solve time is wall clock per problem (the generator: one problem per call, batch 1).
Writes ``methods.json``, ``methods.md``, ``methods_hist.png``, ``methods_trajectories.png`` and
``methods_orientation.png`` (the rotation part of the network's and the optimizer's plans).
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import time
from pathlib import Path

import numpy as np

from se3gym.bench.common import RESULTS_DIR, earlier_result, machine_info, markdown_table, write_results

METHODS = {"ours": "Ours", "refine": "Ours + refinement", "polish": "Ours + energy refinement",
           "polish-free": "Ours + energy refinement (free T)",
           "fast": "Ours + fast refinement (free T, 12 steps)",
           "opt": "Reference optimizer",
           "opt-free": "Reference optimizer (free T)", "bvp": "BVP-Opt", "pinn": "BVP-NN"}
SOLVER_FUNCS = {"opt": "optimize", "opt-free": "optimize", "bvp": "bvp_opt", "pinn": "bvp_nn"}
#: per-sample figure keys and their column titles
COLUMNS = (("energy", "Energy"), ("el", "E.L. (RMS)"), ("bnd", "Vel/Acc"), ("pose", "Pose"),
           ("T", "T [s]"), ("dyn", "Dyn. viol."), ("time_s", "Solve time [s]"))
ALPHA_T = 50.0  # the reference optimizer's default time weight (objective J_3 + alpha_t T)
#: the generator's rows and the ``refine`` argument of ``Generator.plan`` each runs with
GENERATOR_ROWS = {"ours": False, "refine": True, "polish": "energy", "polish-free": "optimal", "fast": "fast"}
#: rows of the per-problem objective-ratio table (against the free-T optimizer)
RATIO_ROWS = ("ours", "fast", "polish-free")


def add_common_args(parser: argparse.ArgumentParser, n_default: int, n_help: str = "problems per metric family",
                    checkpoint_help: str = "generator checkpoint (default: the shipped one)") -> None:
    """Arguments the methods, speed and ablation runners share."""
    parser.add_argument("--checkpoint", type=Path, default=None, help=checkpoint_help)
    parser.add_argument("--n", type=int, default=n_default, help=n_help)
    parser.add_argument("--seed", type=int, default=0, help="problem seed")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="output folder")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser, 30)
    parser.add_argument("--methods", default=",".join(METHODS), help="comma list of " + ", ".join(METHODS))
    parser.add_argument("--families", nargs="+", default=["W0,WH,WB,WC,WCB"], metavar="F",
                        help="metric families, comma- or space-separated")
    parser.add_argument("--max-iter", type=int, default=100, help="iteration budget of the baselines (paper: 100)")
    parser.add_argument("--opt-max-iter", type=int, default=1000,
                        help="SLSQP iteration budget of the reference optimizer rows (the yardstick is run to convergence)")
    parser.add_argument("--pinn-steps", type=int, default=1500, help="training steps of each BVP-NN instance")
    parser.add_argument("--n-steps", type=int, default=64, help="Magnus-4 steps of every terminal pose")
    parser.add_argument("--n-points", type=int, default=100, help="collocation points of EL residual and violation")
    parser.add_argument("--traj-per-cell", type=int, default=4, help="trajectories per (family, phase) in the figure")
    parser.add_argument("--workers", type=int, default=1, help="processes for the solver rows (one problem set each)")
    parser.add_argument("--merge", action="store_true",
                        help="keep the rows of OUT/methods.json this run does not compute (same problems and checkpoint)")
    parser.add_argument("--previous", type=Path, default=None,
                        help="a methods.json of another checkpoint on the same problems: its per-problem objective "
                             "rows are shown beside this run's (e.g. the previous export's)")


def command_line(runner: str, args: argparse.Namespace) -> str:
    """The ``se3gym bench RUNNER ...`` command that reproduces ``args`` (every option spelled out)."""
    parts = ["se3gym", "bench", runner]
    for k, v in vars(args).items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            parts += [flag] if v else []
        elif isinstance(v, (list, tuple)):
            parts += [flag, ",".join(str(x) for x in v)]
        elif v is not None:
            parts += [flag, str(v)]
    return " ".join(parts)


def parse_list(text, allowed, what: str) -> list[str]:
    """Names from ``allowed`` (``se3gym.cli.split_names``: comma- or space-separated, as in ``se3gym data``)."""
    from se3gym.cli import split_names

    return split_names(text, allowed, what)


def load_generator(checkpoint):
    from se3gym.generator import Generator

    return Generator.pretrained() if checkpoint is None else Generator.load(checkpoint)


def checkpoint_info(checkpoint) -> dict:
    """Path and SHA-256 of the checkpoint a result was made with."""
    import hashlib

    from se3gym.generator.pretrained import pretrained_path

    path = Path(pretrained_path() if checkpoint is None else checkpoint)
    return {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def benchmark_problems(family: str, n: int, seed: int, dtype=None):
    """``n`` independent problems of ``family``, split evenly over RR, RM, MM (first phases get
    the remainder), as one float64 :class:`~se3gym.generator.data.ProblemSet`."""
    import torch

    from se3gym.generator.data import PHASES, DataConfig, ProblemSet, sample_problems, split
    from se3gym.generator.train import _seed

    cfg = dataclasses.replace(DataConfig(), perturbed_copies=0, reverse_pairs=False)
    sets = []
    for ph, k in zip(PHASES, split(n, [1] * len(PHASES))):
        if k:
            g = torch.Generator().manual_seed(_seed(seed, "bench", family, ph))
            sets.append(sample_problems(family, ph, k, cfg, g, dtype or torch.float64))
    return ProblemSet.cat(sets)


def figures(poly, bd, W, s: int, limits, n_steps: int, n_points: int) -> dict[str, np.ndarray]:
    """Per-problem figures of a batch (N,) of plans: pose, energy, el, dyn, T, bnd (float arrays).

    ``pose`` = ``|log(gT^-1 g_hat_T)|_W^2`` with ``n_steps`` Magnus-4 steps; ``el`` = RMS of
    ``|E_s|_W`` over ``n_points`` points; ``dyn`` = ``Limits.violation``; ``bnd`` = the
    dimensionless boundary-data error ``sum_k sum_end |(xi^(k) - target) / bound_k|^2``.
    """
    from se3gym.generator.losses import boundary_error
    from se3gym.solvers.report import measure

    rows: dict[str, list[float]] = {k: [] for k in ("pose", "energy", "el", "dyn", "T", "bnd")}
    for i in range(W.shape[0]):
        m = measure(poly[i], bd[i], W[i], s, limits, n_steps=n_steps, n_points=n_points)
        for k, key in (("pose", "pose_error"), ("energy", "energy"), ("el", "el_residual"),
                       ("dyn", "dyn_violation"), ("T", "T")):
            rows[k].append(m[key])
        rows["bnd"].append(float(boundary_error(poly[i], bd[i], s, limits)) if s >= 2 else 0.0)
    return {k: np.asarray(v, dtype=float) for k, v in rows.items()}


def solver(name: str):
    """The solver function behind method ``name`` or None where the solvers package lacks it."""
    import se3gym.solvers as solvers

    return getattr(solvers, SOLVER_FUNCS[name], None)


def _call(fn, bd, W, s, T, limits, max_iter: int, n_steps: int, pinn_steps: int | None = None):
    """Call a solver with the keywords it accepts (the baselines' signatures differ: BVP-Opt takes no
    limits, BVP-NN's budget is its training ``steps``)."""
    kw = {"s": s, "T": T, "limits": limits, "max_iter": max_iter, "n_steps": n_steps}
    if pinn_steps is not None:
        kw["steps"] = pinn_steps
    params = inspect.signature(fn).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        kw = {k: v for k, v in kw.items() if k in params}
    return fn(bd, W, **kw)


def run_family(gen, method: str, ps, T_ours, args) -> dict[str, list]:
    """Per-problem records of one method on one family's problems."""
    import torch

    s, lim, bd, W = gen.s, gen.cfg.limits, ps.boundary(), ps.W
    plans, success, times, reasons = [], [], [], []
    fn = None if method in GENERATOR_ROWS else solver(method)
    mode = GENERATOR_ROWS.get(method)
    if fn is None:  # untimed warm-up: first-call costs (lazy compilation, allocations) are not solve time
        gen.plan(bd[:1], W[:1], refine=mode, warn=False)
    for i in range(len(ps)):
        t0 = time.perf_counter()
        if fn is None:
            poly, info = gen.plan(bd[i:i + 1], W[i:i + 1], refine=mode, return_info=True, warn=False)
            dt = time.perf_counter() - t0
            ok = bool(info.converged[0]) if mode else bool(info.finite[0]) and float(poly.T[0]) <= lim.T_max
            plans.append(poly[0])
            reasons.append("converged" if ok else "not converged" if mode else "non-finite plan")
        else:
            T = None if method == "opt-free" else float(T_ours[i])
            try:
                budget = args.opt_max_iter if method in ("opt", "opt-free") else args.max_iter
                poly, rep = _call(fn, bd[i], W[i], s, T, lim, budget, args.n_steps, args.pinn_steps)
                ok, reason = bool(rep.success), rep.reason
            except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:  # a diverged solve is a failure
                poly, ok, reason = None, False, f"raised {type(exc).__name__}: {exc}"
            dt = time.perf_counter() - t0
            plans.append(poly)
            reasons.append(reason)
        success.append(ok)
        times.append(dt)
    from se3gym.trajectory import TwistPolynomial

    # a solver may return a non-finite plan (a failure): its figures are NaN, left out of the means
    finite = [i for i, p in enumerate(plans)
              if p is not None and bool(torch.isfinite(p.normalized).all() and torch.isfinite(p.T))]
    rec = {k: [float("nan")] * len(plans) for k in ("pose", "energy", "el", "dyn", "T", "bnd")}
    if finite:
        idx = torch.tensor(finite)
        stacked = TwistPolynomial.from_normalized(torch.stack([plans[i].normalized for i in finite]),
                                                  torch.stack([plans[i].T for i in finite]))
        for k, v in figures(stacked, bd[idx], W[idx], s, lim, args.n_steps, args.n_points).items():
            for i, x in zip(finite, v.tolist()):
                rec[k][i] = x
    for i in set(range(len(plans))) - set(finite):
        success[i] = False
        reasons[i] += "" if plans[i] is None else "; non-finite plan"
    rec.update(success=success, time_s=times, reason=reasons, phase=ps.phase_names)
    return rec


def solver_task(args: argparse.Namespace, family: str, method: str, T_ours: list[float]) -> dict[str, list]:
    """``run_family`` of one solver method in a worker process (one torch thread)."""
    import torch

    torch.set_num_threads(1)
    gen = load_generator(args.checkpoint)
    gen.cfg = dataclasses.replace(gen.cfg, n_steps=args.n_steps)
    return run_family(gen, method, benchmark_problems(family, args.n, args.seed), T_ours, args)


def mean_std(values) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return (float(v.mean()), float(v.std())) if v.size else (float("nan"), float("nan"))


def cell(values) -> str:
    """``mean (std)`` of per-sample values, 3 decimals or 3 significant digits."""
    m, s = mean_std(values)
    return f"{_fmt(m)} ({_fmt(s)})"


def summarize(rec: dict[str, list]) -> dict:
    """Success rate [%] and mean/std of every figure of one method's records."""
    out = {"n": len(rec["success"]), "success_rate": 100.0 * float(np.mean(rec["success"])) if rec["success"] else float("nan")}
    for key, _ in COLUMNS:
        out[key] = dict(zip(("mean", "std"), mean_std(rec[key])))
    return out


def table(rows: list[tuple[str, str, dict]]) -> str:
    """Markdown table: Family | Method | Success [%] | COLUMNS (mean (std))."""
    header = ["Family", "Method", "Success [%]"] + [c for _, c in COLUMNS]
    body = []
    for fam, label, summ in rows:
        body.append([fam, label, f"{summ['success_rate']:.1f}"]
                    + [f"{_fmt(summ[k]['mean'])} ({_fmt(summ[k]['std'])})" for k, _ in COLUMNS])
    return markdown_table(header, body)


def _fmt(x: float) -> str:
    return f"{x:.3f}" if (1e-3 <= abs(x) < 1e4 or x == 0) else f"{x:.3g}"


def _objective(rec: dict) -> np.ndarray:
    """Per-problem ``J_3 + alpha_t T`` (the free-duration optimizer's objective)."""
    return np.asarray(rec["energy"]) + ALPHA_T * np.asarray(rec["T"])


MERGE_KEYS = ("n", "seed", "n_steps", "n_points")
#: settings a cached (family, method) record must share with the run that reuses it
CACHE_KEYS = MERGE_KEYS + ("max_iter", "opt_max_iter", "pinn_steps")


class _Cache:
    """Per-(family, method) records of an interrupted run in ``OUT/methods.partial.json``, written
    atomically after each one; a rerun with the same problems, budgets and checkpoint reuses them
    (so a long run resumes), and a finished run removes the file."""

    def __init__(self, path: Path, args: argparse.Namespace, checkpoint_sha256: str | None = None):
        import json

        self.path = path
        self.key = {k: getattr(args, k) for k in CACHE_KEYS}
        self.key["checkpoint_sha256"] = checkpoint_sha256 or checkpoint_info(args.checkpoint)["sha256"]
        self.data: dict = {}
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except (OSError, ValueError):
                old = {}
            if old.get("key") == self.key:
                self.data = old.get("records", {})
                print(f"resuming: {sum(len(v) for v in self.data.values())} (family, method) rows from {path}")

    def get(self, fam: str, m: str):
        return self.data.get(fam, {}).get(m)

    def put(self, fam: str, m: str, rec: dict) -> dict:
        import json

        from se3gym._io import atomic_write_text

        self.data.setdefault(fam, {})[m] = rec
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps({"key": self.key, "records": self.data}, default=float))
        return rec

    def clear(self) -> None:
        self.path.unlink(missing_ok=True)


def _merge(records: dict, methods: list[str], families: list[str], args: argparse.Namespace,
           checkpoint_sha256: str) -> list[str]:
    """Add the rows of ``args.out/methods.json`` that this run did not compute to ``records`` (in
    place); the earlier run must have the same problems, discretization and checkpoint. Returns its
    command(s)."""
    import json

    path = Path(args.out) / "methods.json"
    if not path.exists():
        raise ValueError(f"--merge: no earlier result at {path}")
    old = json.loads(path.read_text())
    for k in MERGE_KEYS:
        if old["settings"].get(k) != getattr(args, k):
            raise ValueError(f"--merge: {path} was made with {k} = {old['settings'].get(k)!r}, this run has "
                             f"{getattr(args, k)!r}; the rows would not be comparable")
    if old["checkpoint"].get("sha256") != checkpoint_sha256:
        raise ValueError(f"--merge: {path} was made with another generator checkpoint")
    missing = [f for f in families if f not in old["samples"]]
    if missing:
        raise ValueError(f"--merge: {path} has no rows for {', '.join(missing)}")
    for fam in families:
        for m, rec in old["samples"][fam].items():
            if m not in methods and m in METHODS:
                records[fam][m] = rec
    kept = []  # an earlier command whose rows this run recomputes all is superseded
    for c in old.get("commands") or [old["command"]]:
        words = c.split()
        rows = set(words[words.index("--methods") + 1].split(",")) if "--methods" in words[:-1] else None
        if rows is None or not rows <= set(methods):
            kept.append(c)
    return kept


def settings(args: argparse.Namespace) -> dict:
    """The parsed arguments as JSON values."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}


def duration_table(records: dict, families: list[str]) -> tuple[str, dict]:
    """Generator T against the optimal T (free-duration optimizer), per family."""
    rows, out = [], {}
    extra = [m for m in ("polish", "polish-free", "fast") if all(m in records[f] for f in families)]
    for fam in families + ["all"]:
        fams = families if fam == "all" else [fam]
        t_g = np.concatenate([records[f]["ours"]["T"] for f in fams])
        t_o = np.concatenate([records[f]["opt-free"]["T"] for f in fams])
        o_g = np.concatenate([_objective(records[f]["ours"]) for f in fams])
        o_o = np.concatenate([_objective(records[f]["opt-free"]) for f in fams])
        out[fam] = {"T_ours": mean_std(t_g), "T_opt": mean_std(t_o), "T_ratio": mean_std(t_g / t_o),
                    "objective_ratio": mean_std(o_g / o_o), "objective_ratio_of_means": _ratio_of_means(o_g, o_o)}
        rows.append([fam, cell(t_g), cell(t_o), cell(t_g / t_o), cell(o_g / o_o), _fmt(_ratio_of_means(o_g, o_o))])
        for m in extra:
            o_p = np.concatenate([_objective(records[f][m]) for f in fams])
            out[fam][f"{m}_objective_ratio"] = mean_std(o_p / o_o)
            out[fam][f"{m}_objective_ratio_of_means"] = _ratio_of_means(o_p, o_o)
            rows[-1] += [cell(o_p / o_o), _fmt(_ratio_of_means(o_p, o_o))]
    head = ["Family", "T ours [s]", "T optimal [s]", "T ours / T optimal", f"(J+{ALPHA_T:g}T) ours / optimal",
            "ratio of means"]
    for m in extra:
        head += [f"{METHODS[m]} / optimal", "ratio of means"]
    return markdown_table(head, rows), out


def previous_ratios(path: Path, args: argparse.Namespace, families: list[str], sha256: str) -> dict:
    """``--previous``: the per-problem objective figures of an earlier ``methods.json`` made on the same
    problems (``n``, ``seed``, every family) with another checkpoint; errors name what differs."""
    prev, differ = earlier_result(path, "--previous", "a methods result with per-problem objective rows",
                                  ("n", "seed"), args, need=("objective_ratio", "checkpoint"))
    ratios, ck = prev["objective_ratio"], (prev["checkpoint"] or {}).get("sha256")
    if ck is None:
        raise ValueError(f"--previous {path}: not a methods result with per-problem objective rows (no checkpoint hash)")
    differ += [f"family {f} missing" for f in families if f not in ratios]
    if differ:
        raise ValueError(f"--previous {path} is not on this run's problems: " + ", ".join(differ))
    if ck == sha256:
        raise ValueError(f"--previous {path} was made with this run's own checkpoint ({sha256[:8]})")
    return {"path": str(path), "checkpoint": ck, "objective_ratio": ratios, "labels": prev.get("methods", {})}


def ratio_table(records: dict, families: list[str], previous: dict | None = None) -> tuple[str, dict]:
    """Per-problem ``(J_3 + alpha_t T) / optimum`` (the free-T optimizer's) of the generator rows
    :data:`RATIO_ROWS`: median, 90th percentile, worst, problems above 2x and within 1.2x, per family;
    with ``previous`` (:func:`previous_ratios`) the same figures of that checkpoint after each family's."""
    rows, out = [], {}
    methods = [m for m in RATIO_ROWS if all(m in records[f] for f in families)]
    for fam in families + ["all"]:
        fams = families if fam == "all" else [fam]
        o_o = np.concatenate([_objective(records[f]["opt-free"]) for f in fams])
        out[fam] = {}
        for m in methods:
            r = np.concatenate([_objective(records[f][m]) for f in fams]) / o_o
            r = r[np.isfinite(r)]
            if not r.size:
                continue
            st = {"median": float(np.median(r)), "p90": float(np.percentile(r, 90)), "worst": float(r.max()),
                  "above_2x": int((r > 2.0).sum()), "within_1_2x": float((r <= 1.2).mean()), "n": int(r.size)}
            out[fam][m] = st
            rows.append([fam, METHODS[m], _fmt(st["median"]), _fmt(st["p90"]), _fmt(st["worst"]),
                         f"{st['above_2x']}/{st['n']}", f"{100 * st['within_1_2x']:.0f} %"])
        for m, st in (previous["objective_ratio"].get(fam, {}) if previous else {}).items():
            label = previous["labels"].get(m, METHODS.get(m, m))  # its own label (e.g. another budget)
            rows.append([fam, f"{label}, previous checkpoint `{previous['checkpoint'][:8]}`",
                         _fmt(st["median"]), _fmt(st["p90"]), _fmt(st["worst"]), f"{st['above_2x']}/{st['n']}",
                         f"{100 * st['within_1_2x']:.0f} %"])
    head = ["Family", "Method", "median", "90th percentile", "worst", "above 2x", "within 1.2x"]
    return markdown_table(head, rows), out


def _orientation_paths(gen, families, k: int, seed: int, n: int, n_steps: int, max_iter: int) -> dict:
    """``R(t) v`` (``v = (1, 1, 1) / sqrt(3)``) along the network's plans and the free-T optimizer's
    for the first ``k`` benchmark problems of each family: family -> {"ours", "opt"} -> (k, N, 3)."""
    import torch

    from se3gym.solvers import optimize

    v = torch.ones(3, dtype=torch.float64) / 3 ** 0.5
    out = {}
    for fam in families:
        ps = benchmark_problems(fam, n, seed)[:k]
        bd, W = ps.boundary(), ps.W
        ours = gen.plan(bd, W, warn=False)
        opt = []
        for i in range(len(ps)):
            poly, _ = optimize(bd[i], W[i], gen.s, None, gen.cfg.limits, degree=gen.cfg.degree, max_iter=max_iter,
                               n_steps=n_steps)
            opt.append(poly)
        with torch.no_grad():
            out[fam] = {"ours": (ours.poses(n_steps)[..., :3, :3] @ v).numpy(),
                        "opt": np.stack([(p.poses(n_steps)[..., :3, :3] @ v).numpy() for p in opt])}
    return out


def _ratio_of_means(a: np.ndarray, b: np.ndarray) -> float:
    """``mean(a) / mean(b)`` over the problems where both are finite."""
    ok = np.isfinite(a) & np.isfinite(b)
    return float(a[ok].mean() / b[ok].mean()) if ok.any() else float("nan")


def _traj_paths(gen, families, k: int, seed: int, n_steps: int) -> dict:
    """Ours' position paths, same end poses in every cell (the paper's diverse-trajectory figure)."""
    import torch

    from se3gym.generator.data import PHASES

    g_fixed = benchmark_problems(families[0], 1, seed + 1).g[:1]
    out = {}
    for fam in families:
        for ph in PHASES:
            ps = benchmark_problems(fam, 3 * k, seed + 2)
            ps = ps[ps.phase == PHASES.index(ph)]
            ps = dataclasses.replace(ps, g=g_fixed.expand(len(ps), 4, 4).clone())
            poly = gen.plan(ps.boundary(), ps.W, warn=False)
            with torch.no_grad():
                out[(fam, ph)] = poly.poses(n_steps)[..., :3, 3].numpy()
    return out


def run(args: argparse.Namespace) -> int:
    import torch

    from se3gym.bench import plots
    from se3gym.generator.data import FAMILIES, PHASES

    for name in ("n", "max_iter", "opt_max_iter", "pinn_steps", "n_steps", "n_points", "threads", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    methods = parse_list(args.methods, list(METHODS), "methods")
    families = parse_list(args.families, list(FAMILIES), "families")
    missing = [m for m in methods if m in SOLVER_FUNCS and solver(m) is None]
    if missing:
        print(f"note: se3gym.solvers has no {', '.join(SOLVER_FUNCS[m] for m in missing)} yet; skipping {', '.join(missing)}")
    methods = [m for m in methods if m not in missing]
    torch.set_num_threads(args.threads)
    gen = load_generator(args.checkpoint)
    gen.cfg = dataclasses.replace(gen.cfg, n_steps=args.n_steps)  # one discretization for all methods
    records: dict[str, dict[str, dict]] = {}
    t_start = time.perf_counter()

    def done(fam: str, m: str) -> None:
        print(f"{fam} {METHODS[m]}: {summarize(records[fam][m])['success_rate']:.0f}% success "
              f"({time.perf_counter() - t_start:.0f} s so far)", flush=True)

    ckpt = checkpoint_info(args.checkpoint)
    previous = None if args.previous is None else previous_ratios(args.previous, args, families, ckpt["sha256"])
    cache = _Cache(Path(args.out) / "methods.partial.json", args, ckpt["sha256"])
    T_ours = {}
    for fam in families:  # the generator rows first: the fixed-T baselines get exactly "Ours"' T
        ps = benchmark_problems(fam, args.n, args.seed)
        records[fam] = {}
        for m in GENERATOR_ROWS:
            if m in methods:
                records[fam][m] = cache.get(fam, m) or cache.put(fam, m, run_family(gen, m, ps, None, args))
                done(fam, m)
        T_ours[fam] = records[fam]["ours"]["T"] if "ours" in methods else run_family(gen, "ours", ps, None, args)["T"]
    tasks = []
    for fam, m in [(fam, m) for fam in families for m in methods if m in SOLVER_FUNCS]:
        cached = cache.get(fam, m)
        if cached is not None:
            records[fam][m] = cached
            done(fam, m)
        else:
            tasks.append((fam, m))
    if args.workers > 1 and len(tasks) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {(fam, m): pool.submit(solver_task, args, fam, m, T_ours[fam]) for fam, m in tasks}
            for (fam, m), fut in futures.items():
                records[fam][m] = cache.put(fam, m, fut.result())
                done(fam, m)
    else:
        for fam, m in tasks:
            records[fam][m] = cache.put(fam, m, run_family(gen, m, benchmark_problems(fam, args.n, args.seed),
                                                           T_ours[fam], args))
            done(fam, m)
    commands = [command_line("methods", args)]
    if args.merge:
        commands = _merge(records, methods, families, args, ckpt["sha256"]) + commands
        methods = [m for m in METHODS if m in records[families[0]]]
    records = {fam: {m: records[fam][m] for m in methods} for fam in families}  # table order
    summary = {fam: {m: summarize(records[fam][m]) for m in methods} for fam in families}
    pooled = {m: {k: sum((records[f][m][k] for f in families), []) for k in records[families[0]][m]} for m in methods}
    summary["all"] = {m: summarize(pooled[m]) for m in methods}
    head = table([("all", METHODS[m], summary["all"][m]) for m in methods])
    per_family = table([(f, METHODS[m], summary[f][m]) for f in families for m in methods])
    result = {"machine": machine_info(), "checkpoint": ckpt,
              "command": " && ".join(commands), "commands": commands, "settings": settings(args),
              "methods": {m: METHODS[m] for m in methods}, "families": families, "summary": summary,
              "samples": records, "wall_s": time.perf_counter() - t_start}
    md = [f"# Benchmark comparison\n\nCommand{'s' if len(commands) > 1 else ''}: "
          + " then ".join(f"`{c}`" for c in commands) + "\n\n"
          f"{args.n} problems per metric family (RR/RM/MM evenly), seed {args.seed}, "
          f"{args.n_steps} Magnus-4 steps and {args.n_points} collocation points for every method; fixed-T "
          f"baselines use the generator's T; baseline budget {args.max_iter} iterations (BVP-NN: {args.pinn_steps} "
          f"training steps), reference optimizer {args.opt_max_iter} SLSQP iterations; solver processes as `--workers` "
          f"in each command. Mean (std) per problem.\n",
          "## All families\n", head, "\n## Per family\n", per_family]
    if "ours" in methods and "opt-free" in methods:
        dmd, result["duration"] = duration_table(records, families)
        md += ["\n## Generator duration against the optimal one\n", dmd]
        rmd, result["objective_ratio"] = ratio_table(records, families, previous)
        note = "" if previous is None else (
            f" Rows marked \"previous checkpoint\" are `{previous['checkpoint'][:8]}`'s on the same problems, "
            f"from `{previous['path']}`.")
        md += ["\n## Per-problem objective against the optimum\n",
               f"`(J_3 + {ALPHA_T:g} T) / optimum` per problem, the optimum the free-T reference optimizer's.{note}\n", rmd]
        if previous is not None:
            result["previous"] = previous
    md.append("\nSuccess: Ours — finite plan with T <= T_max; Ours + refinement — pose error <= the refinement "
              "tolerance; Ours + energy refinement — the same after the energy polish at the generator's T; solvers — their own convergence report. Energy J_3, E.L. = RMS |E_3|_W, Vel/Acc = "
              "dimensionless boundary-data error, Pose = |log(gT^-1 g_hat_T)|_W^2, Dyn. viol. = c_dyn.")
    if missing:
        md.append(f"\nNot run (solver missing from se3gym.solvers): {', '.join(METHODS[m] for m in missing)}.")
    text = "\n".join(md)
    print(text)
    out = Path(args.out)
    write_results(out, "methods", result, text)  # the results first: a plotting failure loses nothing
    cache.clear()
    hist = {METHODS[m]: {k: pooled[m][k] for k, _ in plots.HIST_FIGURES} for m in methods}
    plots.histograms(hist, out / "methods_hist.png", title="Per-sample figures, all families")
    if "ours" in methods:
        paths = _traj_paths(gen, families, args.traj_per_cell, args.seed, args.n_steps)
        plots.trajectory_grid(paths, families, PHASES, out / "methods_trajectories.png",
                              title="Ours: same end poses, metric family (rows) x phase (columns)")
        orient = _orientation_paths(gen, families, 3, args.seed, args.n, args.n_steps, args.opt_max_iter)
        plots.orientation_grid(orient, families, out / "methods_orientation.png",
                               title="Orientation R(t) v on the unit sphere, v = (1,1,1)/sqrt(3): "
                                     "ours (solid) vs the free-T optimizer (dashed), 3 problems per family")
    return 0
