"""Train a residual policy on ``SE3Waypoints-v0``: vector envs, evaluation callback, checkpoints.

``train(TrainConfig(...))`` writes under ``out_dir``: ``{algo}_final.zip`` (the last model),
``best_model.zip`` (best mean evaluation return, SB3's ``EvalCallback``), ``eval/evaluations.npz``,
``logs/progress.csv`` (SB3's training log: returns, episode lengths, losses per rollout),
``monitor/*.monitor.csv`` (every training episode's return, length and time),
``checkpoints/{algo}_<steps>_steps.zip`` and ``train_config.json``.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from policies.residual import ALGOS, PolicyConfig, make_model
from se3gym._io import atomic_write_text

__all__ = ["ENV_ID", "TrainConfig", "load_config", "make_envs", "train"]

#: Per-episode fields of the monitor CSVs besides return, length and time (the learning curve's).
MONITOR_KEYS = ("is_success", "crashed", "course_time")

#: The id workers use: the ``se3gym:`` prefix makes each worker import se3gym (which registers it).
ENV_ID = "se3gym:SE3Waypoints-v0"


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One training run.

    Attributes:
        algo: ``"ppo"`` or ``"sac"``.
        timesteps: environment steps (segments) to train for.
        n_envs: parallel environments (lanes of one batched vector env, or processes).
        vec_env: ``"batched"`` (default): the lanes of one in-process
            :class:`~se3gym.envs.vector.SE3WaypointsVectorEnv` (batched proposals and flights,
            through :class:`~se3gym.envs.sb3.SB3VecEnv`); ``"subproc"``: one process per env
            (``SubprocVecEnv`` if > 1).
        seed: seed of the model and of the training courses.
        generator: generator checkpoint name (``"pretrained"``, ``"stage1"``, ``"stage2"``) or path.
        env: ``WaypointsConfig`` overrides (field -> value).
        eval_freq: evaluate every this many steps (all envs together); 0 disables.
        n_eval_episodes: courses per evaluation; eval_seed: seed of the evaluation env, re-applied
            before every evaluation (the same courses each time).
        checkpoint_freq: save a checkpoint every this many steps; 0 disables.
        out_dir: output folder.
        progress_bar: SB3's progress bar (needs tqdm and rich).
        tensorboard: also write TensorBoard event files to ``logs/`` (``pip install tensorboard``,
            or the ``se3gym[tensorboard]`` extra; ``tensorboard --logdir OUT/logs``).
        torch_threads: torch threads per process.
        init: start from this saved model (same algo) instead of a fresh zero-residual one.
    """

    algo: str = "ppo"
    timesteps: int = 10_000
    n_envs: int = 1
    vec_env: str = "batched"
    seed: int = 0
    generator: str = "pretrained"
    env: dict = field(default_factory=dict)
    eval_freq: int = 1_000
    n_eval_episodes: int = 5
    eval_seed: int = 900_000
    checkpoint_freq: int = 2_000
    out_dir: str = "runs/rl"
    progress_bar: bool = True
    tensorboard: bool = False
    torch_threads: int = 1
    init: str | None = None

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        for name in ("timesteps", "n_envs", "n_eval_episodes", "torch_threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TrainConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("eval_freq", "checkpoint_freq"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"TrainConfig.{name} must be an int >= 0, got {v!r}")
        if self.tensorboard:
            import importlib.util

            if importlib.util.find_spec("tensorboard") is None:
                raise ValueError("TrainConfig.tensorboard needs the tensorboard package: pip install tensorboard "
                                 "(or se3gym[tensorboard])")
        if self.vec_env not in ("batched", "subproc"):
            raise ValueError(f"TrainConfig.vec_env must be 'batched' or 'subproc', got {self.vec_env!r}")
        from se3gym.envs.waypoints import WaypointsConfig

        unknown = set(self.env) - {f.name for f in dataclasses.fields(WaypointsConfig)}
        if unknown:
            raise ValueError(f"TrainConfig.env has unknown WaypointsConfig fields {sorted(unknown)}")


def load_config(path: str | Path) -> tuple[TrainConfig, PolicyConfig]:
    """A TOML file with ``[train]`` (TrainConfig fields), ``[policy]`` (PolicyConfig fields) and
    ``[env]`` (WaypointsConfig overrides) tables -> the two configs; unknown keys are refused."""
    import tomllib

    from se3gym.paths import resolve

    path = resolve(path)
    try:
        with open(path, "rb") as f:
            d = tomllib.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"RL config not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path} is not valid TOML: {exc}") from None
    unknown = set(d) - {"train", "policy", "env"}
    if unknown:
        raise ValueError(f"{path}: unknown tables {sorted(unknown)} (expected [train], [policy], [env])")
    out = []
    for cls, table in ((TrainConfig, "train"), (PolicyConfig, "policy")):
        vals = dict(d.get(table, {}))
        bad = set(vals) - {f.name for f in dataclasses.fields(cls)}
        if bad:
            raise ValueError(f"{path}: unknown [{table}] keys {sorted(bad)}")
        if cls is TrainConfig:
            vals["env"] = {**vals.get("env", {}), **d.get("env", {})}
        if "net_arch" in vals:
            vals["net_arch"] = tuple(vals["net_arch"])
        out.append(cls(**vals))
    return out[0], out[1]


def _atomic_checkpoints(**kw):
    """SB3's ``CheckpointCallback`` writing each checkpoint to a temporary file first and renaming it
    (an interrupted save leaves the previous checkpoints whole; resume with ``--init`` on the last)."""
    import os

    from stable_baselines3.common.callbacks import CheckpointCallback

    class AtomicCheckpointCallback(CheckpointCallback):
        def _on_step(self) -> bool:
            if self.n_calls % self.save_freq == 0:
                path = Path(self._checkpoint_path(extension="zip"))
                tmp = path.with_name(path.stem + ".partial.zip")
                self.model.save(tmp)
                os.replace(tmp, path)
                if self.verbose >= 2:
                    print(f"Saving model checkpoint to {path}")
            return True

    return AtomicCheckpointCallback(**kw)


def _seeded_eval_callback(eval_env, seed: int, **kw):
    """SB3's ``EvalCallback`` that re-seeds the evaluation env before every evaluation, so each
    evaluation flies the same courses and ``best_model.zip`` is chosen on a fixed set."""
    from stable_baselines3.common.callbacks import EvalCallback

    class SeededEvalCallback(EvalCallback):
        def _on_step(self) -> bool:
            if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
                self.eval_env.seed(seed)
            return super()._on_step()

    return SeededEvalCallback(eval_env, **kw)


def worker_env(torch_threads: int | None = None, **kwargs):
    """``gymnasium.make(ENV_ID, **kwargs)`` for a vector-env worker, which first sets its process's
    torch threads (the training run's thread policy; the env itself leaves it alone)."""
    import gymnasium

    if torch_threads is not None:
        import torch

        torch.set_num_threads(int(torch_threads))
    return gymnasium.make(ENV_ID, **kwargs)


def make_envs(cfg: TrainConfig, n_envs: int, seed: int, monitor_dir: str | None = None):
    """An SB3 VecEnv of ``n_envs`` monitored ``SE3Waypoints-v0`` envs: the lanes of one batched
    vector env (``cfg.vec_env == "batched"``) or subprocesses (if > 1); with ``monitor_dir`` the
    episodes go to CSV there (one file for the batched env, one per process otherwise)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    if cfg.vec_env == "batched":
        import torch

        from se3gym.envs.sb3 import SB3VecEnv

        torch.set_num_threads(cfg.torch_threads)
        venv = SB3VecEnv(n_envs, seed=seed, generator=str(cfg.generator), **cfg.env)
        if monitor_dir is None:
            return VecMonitor(venv, info_keywords=MONITOR_KEYS)
        Path(monitor_dir).mkdir(parents=True, exist_ok=True)
        return VecMonitor(venv, filename=str(Path(monitor_dir) / "lanes"), info_keywords=MONITOR_KEYS)
    kwargs = {"generator": str(cfg.generator), **cfg.env}
    if n_envs > 1:  # each worker process sets its own threads; in process, the caller's stand
        kwargs["torch_threads"] = cfg.torch_threads
    vec_cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    extra = {"vec_env_kwargs": {"start_method": "forkserver"}} if n_envs > 1 else {}
    return make_vec_env(worker_env, n_envs=n_envs, seed=seed, env_kwargs=kwargs, vec_env_cls=vec_cls,
                        monitor_dir=monitor_dir, monitor_kwargs={"info_keywords": MONITOR_KEYS}, **extra)


def effective_timesteps(cfg: TrainConfig, policy: PolicyConfig) -> int:
    """The steps a run of ``cfg.timesteps`` really takes: PPO collects whole rollouts of
    ``ppo_n_steps x n_envs`` steps, SAC steps all ``n_envs`` envs together, so the budget rounds up
    to a whole number of those (what the progress bar counts)."""
    unit = policy.ppo_n_steps * cfg.n_envs if cfg.algo == "ppo" else cfg.n_envs
    return -(-cfg.timesteps // unit) * unit


def train(cfg: TrainConfig, policy: PolicyConfig | None = None) -> Path:
    """Train; returns the path of the final model."""
    policy = PolicyConfig() if policy is None else policy  # (threads: the command sets cfg.torch_threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    steps = effective_timesteps(cfg, policy)
    if steps != cfg.timesteps:
        what = f"whole rollouts of {policy.ppo_n_steps} x {cfg.n_envs} steps" if cfg.algo == "ppo" else \
            f"all {cfg.n_envs} envs at once"
        print(f"training {steps} steps: {cfg.algo.upper()} collects {what} ({cfg.timesteps} asked)", flush=True)
    atomic_write_text(out / "train_config.json", json.dumps(
        {"train": dataclasses.asdict(cfg), "policy": dataclasses.asdict(policy), "effective_timesteps": steps},
        indent=2) + "\n")
    envs = make_envs(cfg, cfg.n_envs, cfg.seed, monitor_dir=str(out / "monitor"))
    callbacks = []
    eval_env = None
    if cfg.checkpoint_freq:
        callbacks.append(_atomic_checkpoints(save_freq=max(cfg.checkpoint_freq // cfg.n_envs, 1),
                                             save_path=str(out / "checkpoints"), name_prefix=cfg.algo))
    if cfg.eval_freq:
        eval_env = make_envs(cfg, 1, cfg.eval_seed)
        callbacks.append(_seeded_eval_callback(
            eval_env, cfg.eval_seed, n_eval_episodes=cfg.n_eval_episodes, eval_freq=max(cfg.eval_freq // cfg.n_envs, 1),
            deterministic=True, best_model_save_path=str(out), log_path=str(out / "eval"), verbose=0,
            warn=False))  # the evaluation env is one in-process env by design; its type may differ
    try:
        if cfg.init is None:
            model = make_model(cfg.algo, envs, policy, seed=cfg.seed)
        else:
            from policies.residual import load_model

            model = load_model(cfg.init, cfg.algo)
            model.set_env(envs)
            model.set_random_seed(cfg.seed)
        from stable_baselines3.common.logger import configure

        formats = ["csv"] + (["tensorboard"] if cfg.tensorboard else [])
        model.set_logger(configure(str(out / "logs"), formats))  # logs/progress.csv, one row per rollout
        model.learn(total_timesteps=steps, callback=callbacks, progress_bar=cfg.progress_bar,
                    reset_num_timesteps=cfg.init is None)
        final = out / f"{cfg.algo}_final.zip"
        model.save(final)
    finally:
        envs.close()
        if eval_env is not None:
            eval_env.close()
    return final
