"""``se3gym rl train | eval | card``: train a residual policy on SE3Waypoints-v0, compare it with the
zero residual on held-out courses, ship it into ``assets/`` with its card."""
from __future__ import annotations

import argparse
import json


def build_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    t = sub.add_parser("train", help="train a residual PPO or SAC policy (progress bar, eval callback, checkpoints)")
    t.add_argument("--algo", choices=("ppo", "sac"), default="ppo")
    t.add_argument("--timesteps", type=int, default=10_000, help="environment steps (segments) to train for")
    t.add_argument("--n-envs", type=int, default=1, help="parallel environments (SubprocVecEnv if > 1)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--generator", default="pretrained", help="pretrained | stage1 | stage2 | checkpoint path")
    t.add_argument("--n-waypoints", type=int, default=None, help="waypoints per training course")
    t.add_argument("--eval-freq", type=int, default=1_000, help="evaluate every N steps (0: never)")
    t.add_argument("--eval-episodes", type=int, default=5)
    t.add_argument("--checkpoint-freq", type=int, default=2_000, help="checkpoint every N steps (0: never)")
    t.add_argument("--out", default="runs/rl", help="output folder")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--init", default=None, help="continue training this saved model (fine-tuning)")
    t.add_argument("--n-steps", type=int, default=None, help="PPO rollout length per env")
    t.add_argument("--batch-size", type=int, default=None, help="PPO/SAC minibatch size")
    e = sub.add_parser("eval", help="zero residual vs a trained policy on held-out courses (Markdown + JSON)")
    e.add_argument("--policy", default=None, help="trained model (.zip); omit to evaluate the zero residual only")
    e.add_argument("--generator", default="pretrained", help="pretrained | stage1 | stage2 | checkpoint path")
    e.add_argument("--episodes", type=int, default=50, help="held-out courses")
    e.add_argument("--seed0", type=int, default=10_000, help="first held-out course seed")
    e.add_argument("--n-waypoints", type=int, default=None)
    e.add_argument("--out", default="docs/results", help="folder for rl_eval.json / rl_eval.md")
    e.add_argument("--stem", default="rl_eval")
    c = sub.add_parser("card", help="copy a trained model into assets/ and write its card from an rl_eval JSON")
    c.add_argument("--model", required=True, help="trained model (.zip) of an 'rl train' run")
    c.add_argument("--eval", required=True, help="rl_eval.json of 'se3gym rl eval --policy MODEL'")
    c.add_argument("--out", default=None, help="folder (default: assets/)")
    c.add_argument("--name", default="policy_ppo.zip")
    c.add_argument("--note", default=None, help="free text for the card's Notes section (e.g. training history)")


def run(args: argparse.Namespace) -> int:
    if args.action == "card":
        from policies.card import write_card

        dst, card = write_card(args.model, args.eval, args.out, args.name, args.note)
        print(json.dumps({"model": str(dst), "card": str(card)}))
        return 0
    env = {} if args.n_waypoints is None else {"n_waypoints": args.n_waypoints}
    if args.action == "train":
        import dataclasses

        from policies.residual import PolicyConfig
        from policies.train import TrainConfig, train

        policy = PolicyConfig()
        if args.n_steps is not None:
            policy = dataclasses.replace(policy, ppo_n_steps=args.n_steps)
        if args.batch_size is not None:
            policy = dataclasses.replace(policy, ppo_batch_size=args.batch_size, sac_batch_size=args.batch_size)
        cfg = TrainConfig(algo=args.algo, timesteps=args.timesteps, n_envs=args.n_envs, seed=args.seed,
                          generator=args.generator, env=env, eval_freq=args.eval_freq,
                          n_eval_episodes=args.eval_episodes, checkpoint_freq=args.checkpoint_freq,
                          out_dir=args.out, progress_bar=not args.no_progress, init=args.init)
        path = train(cfg, policy)
        print(json.dumps({"model": str(path), "timesteps": args.timesteps, "algo": args.algo}))
        return 0
    from policies.evaluate import evaluate

    payload = evaluate(args.policy, args.generator, n_episodes=args.episodes, seed0=args.seed0, env_kwargs=env,
                       out_dir=args.out, stem=args.stem)
    line = {k: v for k, v in payload.items() if k in ("comparison", "n_episodes")}
    line["summaries"] = {k: {m: s[m]["mean"] for m in s} for k, s in payload["summaries"].items()}
    print(json.dumps(line))
    return 0
