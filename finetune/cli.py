"""``se3gym finetune stage1|stage2|eval``: two-stage quadrotor fine-tuning of the generator.

    se3gym finetune stage1 [--config assets/configs/finetune_stage1.toml] [--init PATH] [--steps N]
    se3gym finetune stage2 [--config assets/configs/finetune_stage2.toml] [--init PATH] [--anchor PATH]
    se3gym finetune eval [--pretrained PATH] [--stage1 PATH] [--stage2 PATH] [--problems N]

Training shows a progress bar, writes atomic snapshots ``OUT_DIR/last.pt`` and resumes from them
(``--no-resume`` starts over); at the end it exports the model-only checkpoint (``export`` in the
config: ``runs/finetune_stage1/generator_quad_stage1.pt`` / ``..._stage2...``; replacing the shipped
``assets/generator_quad_stage{1,2}.pt`` takes ``--export PATH --force``). ``eval`` writes
``runs/finetune_eval/finetune.{md,json}`` (the committed ones: ``--out-dir docs/results --force``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math

from se3gym.cli import HelpFormatter, int_range
from se3gym.paths import ASSETS

DEFAULT_SWEEP = "1,2,3,3.5,4,5,6"  # finetune eval --sweep (the regime's agility is added)


def build_parser(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="stage", required=True, metavar="{stage1,stage2,eval}")
    for stage in ("stage1", "stage2"):
        s = sub.add_parser(stage, help=f"run (or resume) fine-tuning {stage}", formatter_class=HelpFormatter)
        s.add_argument("--config", default=str(ASSETS / "configs" / f"finetune_{stage}.toml"),
                       help="TOML config ([finetune], [loss], [data]" + (", [quad])" if stage == "stage2" else ")"))
        s.add_argument("--init", help="checkpoint to start from (overrides finetune.init)")
        if stage == "stage2":
            s.add_argument("--anchor", help="frozen stage-1 checkpoint of the anchor term (default: the init)")
        s.add_argument("--steps", type=int, help="override finetune.steps")
        s.add_argument("--batch", type=int, help="override finetune.batch")
        s.add_argument("--out-dir", help="override finetune.out_dir (snapshots and log.csv)")
        s.add_argument("--export", help="override finetune.export (model-only checkpoint at the end)")
        s.add_argument("--threads", type=int, help="override finetune.threads (torch threads)")
        s.add_argument("--max-minutes", type=float, help="stop (with a snapshot) after this many minutes")
        s.add_argument("--no-resume", action="store_true", help="ignore an existing OUT_DIR/last.pt")
        s.add_argument("--no-progress", action="store_true", help="no progress bar")
        s.add_argument("--force", action="store_true", help="let --export replace a shipped checkpoint in assets/")
    e = sub.add_parser("eval", help="pretrained vs stage 1 vs stage 2 on held-out problems and flights",
                       formatter_class=HelpFormatter)
    e.add_argument("--regime", choices=tuple(EVAL_REGIMES), default="agile",
                   help="which chain is evaluated and how its courses are flown (se3gym.envs.units.REGIMES): "
                        "'agile' (default): the gentle stages, the agile flights at --agility on 0.25 m-unit courses, "
                        "results as finetune.{md,json}; 'sprint': the sprint stages (stage 1 "
                        "assets/generator_quad_sprint_stage1.pt, stage 2 assets/generator_quad_sprint.pt), the "
                        "sprint config's problems and limits, courses with 1-1.5 m legs on the 0.5 m unit, results "
                        "as finetune_sprint.{md,json}")
    e.add_argument("--pretrained", default=str(ASSETS / "generator.pt"))
    e.add_argument("--stage1", default=None, help="stage-1 checkpoint (default: the regime's)")
    e.add_argument("--stage2", default=None, help="stage-2 checkpoint (default: the regime's)")
    e.add_argument("--extra", action="append", default=[], metavar="NAME=PATH",
                   help="one more checkpoint to evaluate beside them (repeatable), e.g. agile=assets/generator_quad_agile.pt")
    e.add_argument("--problems", type=int_range(1), default=256, help="held-out problems")
    e.add_argument("--config", default=None,
                   help="stage-2 config whose [data] draws the held-out problems and whose [quad] limits "
                        "count the violations (e.g. assets/configs/finetune_stage2_agile.toml; default: the "
                        "regime's: the gentle ranges and limits for 'agile', finetune_stage2_sprint.toml for 'sprint')")
    e.add_argument("--waypoints", type=int, nargs="*", default=None,
                   help="one course per entry, with that many waypoints (0.35-0.6 m legs, 0.15 m/s through them, in "
                        "the config's planning units; default 2 3 4 5 6 with --regime agile, none with sprint, whose "
                        "flights are its sprint courses)")
    e.add_argument("--agile-courses", type=int_range(0), default=50,
                   help="held-out courses of 2-6 waypoints flown at --agility (0: none)")
    e.add_argument("--agility", type=float, default=None,
                   help="agility of the agile (or sprint) flights (default: the regime's, 3.5 or 4.2)")
    from se3gym.envs.course import WAYPOINT_ATTITUDES

    e.add_argument("--waypoint-attitude", choices=WAYPOINT_ATTITUDES, default=None,
                   help="how the agile (or sprint) courses' intermediate waypoints are passed, for every model "
                        "(se3gym fly --waypoint-attitude; default: the regime's, thrust for sprint, level otherwise)")
    e.add_argument("--sweep", default=None,
                   help="agility settings of the speed sweep, comma-separated ('none': no sweep; default "
                        f"{DEFAULT_SWEEP} and the regime's agility)")
    e.add_argument("--sweep-courses", type=int_range(1), default=50, help="courses per model and sweep point")
    e.add_argument("--physics", choices=("ideal", "realistic", "windy"), default="ideal",
                   help="physics preset of the agile flights and the sweep")
    e.add_argument("--out-dir", default="runs/finetune_eval", help="where STEM.{md,json} and STEM_sweep.png go (STEM: finetune, or finetune_sprint with --regime sprint)")
    e.add_argument("--aligned", action="store_true",
                   help="also fly the pretrained model and stage 2 with thrust-aligned plans (se3gym fly --align; "
                        "finetune.aligned) on the agile courses (rows 'pretrained, aligned', 'stage2, aligned' and, with "
                        "ideal physics, 'stage2, aligned (realistic)'), and stage 2 so in the speed sweep")
    e.add_argument("--json", action="store_true", help="print the payload as a last line of JSON")
    e.add_argument("--force", action="store_true", help="replace the results (finetune.* or finetune_sprint.*) in docs/results/")


#: ``finetune eval --regime``: (stage 1, stage 2 as ``se3gym.envs.segment.CHECKPOINTS`` names, config or
#: None, results stem) by regime.
EVAL_REGIMES = {
    "agile": ("stage1", "stage2", None, "finetune"),
    "sprint": ("sprint_stage1", "sprint", "finetune_stage2_sprint.toml", "finetune_sprint"),
}


def _overrides(args: argparse.Namespace) -> dict:
    out = {}
    for arg, key in (("init", "init"), ("steps", "steps"), ("batch", "batch"), ("out_dir", "out_dir"),
                     ("export", "export"), ("max_minutes", "max_minutes"), ("threads", "threads")):
        v = getattr(args, arg, None)
        if v is not None:
            out[key] = v
    if args.no_progress:
        out["progress"] = False
    return out


def run(args: argparse.Namespace) -> int:
    if args.stage == "eval":
        from pathlib import Path

        from finetune.evaluate import evaluate_checkpoints
        from se3gym.outputs import check_dir

        from se3gym.envs.segment import CHECKPOINTS
        from se3gym.envs.units import regime
        from se3gym.paths import resolve

        s1, s2, config, stem = EVAL_REGIMES[args.regime]
        if args.agility is None:
            args.agility = regime(args.regime).agility
        if args.waypoints is None:
            args.waypoints = [2, 3, 4, 5, 6] if args.regime == "agile" else []
        args.stage1 = args.stage1 or str(ASSETS / CHECKPOINTS[s1])
        args.stage2 = args.stage2 or str(ASSETS / CHECKPOINTS[s2])
        if args.config is None and config is not None:
            args.config = str(ASSETS / "configs" / config)
        if args.sweep is None:  # the default settings and the regime's own
            args.sweep = ",".join(f"{a:g}" for a in sorted({float(a) for a in DEFAULT_SWEEP.split(",")}
                                                          | {regime(args.regime).agility}))
        sweep = [] if args.sweep.strip().lower() == "none" else [float(a) for a in args.sweep.split(",") if a.strip()]
        if any(not (math.isfinite(a) and a > 0) for a in sweep + [args.agility]):
            raise ValueError(f"agility settings must be finite numbers > 0, got --agility {args.agility}, --sweep {args.sweep}")
        extra, reserved = {}, ("pretrained", "stage1", "stage2", "stage2 (realistic)", "pretrained, aligned",
                                 "stage2, aligned", "stage2, aligned (realistic)")
        for item in args.extra:
            name, sep, path = item.partition("=")
            if not sep or not name or not path or name in reserved or name in extra:
                raise ValueError(f"--extra must be NAME=PATH with a name not yet used (taken: {', '.join(reserved)}"
                                 f"{', ' if extra else ''}{', '.join(extra)}), got {item!r}")
            path = str(resolve(path))
            if not Path(path).is_file():
                raise FileNotFoundError(f"--extra {name}: checkpoint not found: {path}")
            extra[name] = path
        check_dir(args.out_dir, stems=[stem], force=args.force)
        if sweep:
            from se3gym.outputs import check_file

            check_file(Path(args.out_dir) / f"{stem}_sweep.png", force=args.force, what="speed sweep plot")
        paths = {k: getattr(args, k) for k in ("pretrained", "stage1", "stage2") if Path(getattr(args, k)).is_file()}
        paths.update(extra)
        if not paths:
            raise FileNotFoundError(f"none of the checkpoints exists: {args.pretrained}, {args.stage1}, {args.stage2}")
        data = limits = None
        if args.config is not None:
            import quad_sim
            from finetune.stage2 import load_stage2

            cfg = load_stage2(args.config)
            data, limits = cfg.data, cfg.quad.limits(quad_sim.Quadrotor.crazyflie().params)
        payload = evaluate_checkpoints(paths, n_problems=args.problems, waypoints=tuple(args.waypoints),
                                       data=data, limits=limits, out_dir=args.out_dir, agile_courses=args.agile_courses, agility=args.agility,
                                       sweep=sweep, sweep_courses=args.sweep_courses, physics=args.physics,
                                       regime=args.regime, stem=stem, aligned=args.aligned,
                                       waypoint_attitude=args.waypoint_attitude)
        if args.json:
            print(json.dumps({k: payload[k] for k in ("results", "targets")}, default=float))
        return 0
    from se3gym.generator.loop import check_outputs, wrote_outputs

    if args.stage == "stage1":
        from finetune.stage1 import load_stage1, train_stage1 as train_stage

        cfg = load_stage1(args.config)
        cfg = dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune, **_overrides(args)))
    else:
        from finetune.stage2 import load_stage2, train_stage2 as train_stage

        cfg = load_stage2(args.config)
        cfg = dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune, **_overrides(args)))
        if args.anchor:
            cfg = dataclasses.replace(cfg, quad=dataclasses.replace(cfg.quad, anchor=args.anchor))
    ft = cfg.finetune
    check_outputs(ft, "finetune", force=args.force)
    import torch

    torch.set_num_threads(ft.threads)  # the run's thread count: set here, by the command
    metrics, _ = train_stage(cfg, resume=not args.no_resume)
    wrote_outputs(ft)
    print(json.dumps(metrics, default=float))
    return 0
