"""``se3gym rl train | eval | card | curve``: train a residual policy on SE3Waypoints-v0, compare it
with the zero residual on held-out courses per physics preset, ship it into ``assets/`` with its
card, plot a run's learning curve."""
from __future__ import annotations

import argparse
import json


#: The shipped policy ``rl eval`` compares with the zero residual by default (under ``assets/``).
SHIPPED_POLICY = "policy_ppo.zip"


def build_parser(parser: argparse.ArgumentParser) -> None:
    from se3gym.cli import HelpFormatter, int_range

    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    t = sub.add_parser("train", help="train a residual PPO or SAC policy (progress bar, eval callback, checkpoints)",
                       formatter_class=HelpFormatter)
    t.add_argument("--config", default=None,
                   help="TOML file with [train], [policy] and [env] tables (TrainConfig, PolicyConfig and "
                        "WaypointsConfig fields; e.g. assets/configs/rl_ppo.toml); flags given here override it")
    t.add_argument("--algo", choices=("ppo", "sac"), default=None, help="the algorithm (default ppo)")
    t.add_argument("--timesteps", type=int_range(1), default=None,
                   help="environment steps (segments) to train for (default 10000; PPO rounds up to whole rollouts)")
    t.add_argument("--n-envs", type=int_range(1, 256), default=None,
                   help="parallel environments (default 1; lanes of one batched vector env, see --vec-env)")
    t.add_argument("--vec-env", choices=("batched", "subproc"), default=None,
                   help="batched (default): one in-process vector env (batched proposals and flights); subproc: a "
                        "process per env")
    t.add_argument("--seed", type=int_range(0), default=None, help="seed of the model and the training courses (default 0)")
    t.add_argument("--generator", default=None, help="pretrained (default) | stage1 | stage2 | checkpoint path")
    t.add_argument("--n-waypoints", type=int_range(1, 64), default=None,
                   help="waypoints per training course (default: the env's)")
    t.add_argument("--eval-freq", type=int_range(0), default=None, help="evaluate every N steps (0: never; default 1000)")
    t.add_argument("--eval-episodes", type=int_range(1), default=None, help="courses per evaluation (default 5)")
    t.add_argument("--checkpoint-freq", type=int_range(0), default=None,
                   help="checkpoint every N steps (0: never; default 2000)")
    t.add_argument("--out", default="runs/rl", help="output folder")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--tensorboard", action="store_true",
                   help="also write TensorBoard logs to OUT/logs (needs: pip install tensorboard)")
    t.add_argument("--init", default=None, help="continue training this saved model (fine-tuning)")
    t.add_argument("--n-steps", type=int_range(1), default=None, help="PPO rollout length per env (default 128)")
    t.add_argument("--batch-size", type=int_range(1), default=None, help="PPO/SAC minibatch size (default 64 / 128)")
    t.add_argument("--force", action="store_true", help="let --out be a protected folder (assets/, docs/results/)")
    e = sub.add_parser("eval", help="the shipped (or a given) policy vs the zero residual on held-out courses",
                       formatter_class=HelpFormatter)
    e.add_argument("--policy", default="shipped",
                   help=f"trained model (.zip); 'shipped' (default) is assets/{SHIPPED_POLICY}, 'none' evaluates "
                        "the zero residual only")
    e.add_argument("--generator", default="pretrained", help="pretrained | stage1 | stage2 | checkpoint path")
    e.add_argument("--episodes", type=int_range(1), default=100, help="held-out courses (per physics preset)")
    e.add_argument("--physics", nargs="+", default=["ideal,realistic,windy"], metavar="PRESET",
                   help="physics presets to evaluate under, comma- or space-separated")
    e.add_argument("--seed0", type=int_range(0), default=10_000, help="first held-out course seed")
    e.add_argument("--n-waypoints", type=int_range(1, 64), default=None, help="waypoints per course (default: the env's)")
    e.add_argument("--out", default="runs/rl_eval", help="folder for STEM.json / STEM.md")
    e.add_argument("--stem", default="rl_eval", help="file stem of the outputs")
    e.add_argument("--force", action="store_true", help="replace the outputs in docs/results/")
    c = sub.add_parser("card", help="copy a trained model and write its card from an rl_eval JSON",
                       formatter_class=HelpFormatter)
    c.add_argument("--model", required=True, help="trained model (.zip) of an 'rl train' run")
    c.add_argument("--eval", required=True, help="rl_eval.json of 'se3gym rl eval --policy MODEL'")
    c.add_argument("--out", default="runs/policy",
                   help="folder of the model and its POLICY.md (ship with --out assets --force)")
    c.add_argument("--name", default=SHIPPED_POLICY, help="file name of the copied model")
    c.add_argument("--note", default=None, help="free text for the card's Notes section (e.g. training history)")
    c.add_argument("--force", action="store_true", help="replace the model and card in assets/")
    k = sub.add_parser("curve", help="the learning curve (return, success, crash rate against segments) of a run, as PNG",
                       formatter_class=HelpFormatter)
    k.add_argument("--run", required=True, help="an 'rl train' output folder")
    k.add_argument("--out", default="runs/rl_curve.png", help="the PNG to write")
    k.add_argument("--window", type=int_range(1), default=200, help="training episodes per rolling mean")
    k.add_argument("--title", default=None, help="the plot's title")
    k.add_argument("--force", action="store_true", help="replace the PNG in docs/results/")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from se3gym.outputs import check_dir, check_file, wrote

    if args.action == "curve":
        from policies.curve import learning_curve

        check_file(Path(args.out), force=args.force, what="learning curve")
        wrote(learning_curve(args.run, args.out, window=args.window, title=args.title))
        return 0
    if args.action == "card":
        from policies.card import write_card

        check_file(Path(args.out) / args.name, force=args.force, what="policy")
        check_file(Path(args.out) / "POLICY.md", force=args.force, what="policy card")
        dst, card = write_card(args.model, args.eval, args.out, args.name, args.note)
        wrote(dst, card)
        print(json.dumps({"model": str(dst), "card": str(card)}))
        return 0
    env = {} if args.n_waypoints is None else {"n_waypoints": args.n_waypoints}
    if args.action == "train":
        import dataclasses

        from policies.residual import PolicyConfig
        from policies.train import TrainConfig, train

        from policies.train import load_config

        cfg, policy = load_config(args.config) if args.config else (TrainConfig(), PolicyConfig())
        if args.n_steps is not None:
            policy = dataclasses.replace(policy, ppo_n_steps=args.n_steps)
        if args.batch_size is not None:
            policy = dataclasses.replace(policy, ppo_batch_size=args.batch_size, sac_batch_size=args.batch_size)
        check_dir(args.out, force=args.force, what="run folder (--out)")
        given = {name: getattr(args, flag) for name, flag in (
            ("algo", "algo"), ("timesteps", "timesteps"), ("n_envs", "n_envs"), ("vec_env", "vec_env"), ("seed", "seed"),
            ("generator", "generator"), ("eval_freq", "eval_freq"), ("n_eval_episodes", "eval_episodes"),
            ("checkpoint_freq", "checkpoint_freq"), ("init", "init")) if getattr(args, flag) is not None}
        cfg = dataclasses.replace(cfg, **given, env={**cfg.env, **env}, out_dir=args.out,
                                  progress_bar=not args.no_progress, tensorboard=cfg.tensorboard or args.tensorboard)
        import torch

        torch.set_num_threads(cfg.torch_threads)  # this process's threads: set by the command
        path = train(cfg, policy)
        wrote(*sorted(p for p in Path(args.out).rglob("*") if p.is_file()))
        print(json.dumps({"model": str(path), "timesteps": cfg.timesteps, "algo": cfg.algo}))
        return 0
    from policies.evaluate import evaluate
    from se3gym import paths

    policy = {"shipped": str(paths.ASSETS / SHIPPED_POLICY), "none": None}.get(args.policy, args.policy)
    if policy is not None and not Path(policy).is_file():
        raise FileNotFoundError(f"policy not found: {policy}" + (" (pass --policy none for the zero residual only)"
                                                                  if args.policy == "shipped" else ""))
    check_dir(args.out, stems=[args.stem], force=args.force)
    from quad_sim import PRESETS
    from se3gym.cli import split_names

    presets = split_names(args.physics, PRESETS, "physics")
    payload = evaluate(policy, args.generator, n_episodes=args.episodes, seed0=args.seed0, env_kwargs=env,
                       presets=presets, out_dir=args.out, stem=args.stem)
    line = {"n_episodes": payload["n_episodes"], "presets": {
        name: {"summaries": {k: {m: s[m]["mean"] for m in s} for k, s in res["summaries"].items()},
               **({"user_gain": res["comparison"]["user_gain"], "no_loss": res["comparison"]["no_loss"],
                   "return_diff": res["comparison"]["return_diff_mean"]} if "comparison" in res else {})}
        for name, res in payload["presets"].items()}}
    print(json.dumps(line))
    return 0
