"""Residual policies for ``SE3Waypoints-v0`` (stable-baselines3 PPO and SAC) whose output starts at zero.

The action is a residual on the generator's plan, so an untrained agent should fly exactly the
generator's plans: the last layer of the actor (PPO's ``action_net``, SAC's ``mu``) is zeroed, so the
deterministic action is 0 for every observation until training moves it (PPO: the Gaussian mean is
0; SAC: ``tanh(0) = 0``). Exploration noise comes from ``log_std_init`` only.

:class:`PolicyConfig` holds every trainer knob; :func:`make_model` is the one call site that turns
it into stable-baselines3 keyword arguments.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

__all__ = ["ALGOS", "PolicyConfig", "ZeroResidualActorCritic", "ZeroResidualSACPolicy", "make_model"]

ALGOS = ("ppo", "sac")


class ZeroResidualActorCritic(ActorCriticPolicy):
    """PPO's actor-critic with the action mean's layer zeroed: the mean residual starts at 0."""

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        nn.init.zeros_(self.action_net.weight)
        nn.init.zeros_(self.action_net.bias)


class ZeroResidualSACPolicy(SACPolicy):
    """SAC's policy with the actor's mean layer zeroed (deterministic action tanh(0) = 0) and the
    log-std layer set to the constant ``log_std_init``."""

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        nn.init.zeros_(self.actor.mu.weight)
        nn.init.zeros_(self.actor.mu.bias)
        if isinstance(self.actor.log_std, nn.Linear):
            nn.init.zeros_(self.actor.log_std.weight)
            nn.init.constant_(self.actor.log_std.bias, self.actor_kwargs["log_std_init"])


@dataclass(frozen=True, kw_only=True)
class PolicyConfig:
    """Trainer settings of the residual policies (the environment's are ``WaypointsConfig``).

    Attributes:
        net_arch: hidden layer widths of actor and critic [-].
        log_std_init: initial log standard deviation of the exploration noise (in action units).
        learning_rate: Adam step size.
        gamma: discount per segment [-].
        ppo_n_steps: PPO rollout length per environment [steps]; ppo_batch_size: minibatch [steps];
            ppo_n_epochs: epochs per rollout; gae_lambda, clip_range, ent_coef: PPO's usual.
        sac_buffer_size, sac_batch_size, sac_learning_starts [steps], sac_tau: SAC's usual.
        device: torch device of the networks.
    """

    net_arch: tuple[int, ...] = (64, 64)
    log_std_init: float = -2.0
    learning_rate: float = 3e-4
    gamma: float = 0.98
    ppo_n_steps: int = 128
    ppo_batch_size: int = 64
    ppo_n_epochs: int = 10
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    sac_buffer_size: int = 50_000
    sac_batch_size: int = 128
    sac_learning_starts: int = 200
    sac_tau: float = 0.01
    device: str = "cpu"

    def __post_init__(self) -> None:
        if not self.net_arch or any(not isinstance(w, int) or w < 1 for w in self.net_arch):
            raise ValueError(f"PolicyConfig.net_arch must be positive ints, got {self.net_arch!r}")
        object.__setattr__(self, "net_arch", tuple(self.net_arch))
        for name in ("learning_rate", "gamma", "gae_lambda", "clip_range", "sac_tau"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 1):
                raise ValueError(f"PolicyConfig.{name} must lie in (0, 1], got {v!r}")
        for name in ("ppo_n_steps", "ppo_batch_size", "ppo_n_epochs", "sac_buffer_size", "sac_batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"PolicyConfig.{name} must be an int >= 1, got {v!r}")
        if not math.isfinite(self.log_std_init) or not math.isfinite(self.ent_coef) or self.ent_coef < 0:
            raise ValueError("PolicyConfig.log_std_init must be finite and ent_coef finite and >= 0")


def sb3_kwargs(algo: str, cfg: PolicyConfig) -> dict:
    """The stable-baselines3 constructor keywords for ``algo`` from ``cfg`` (the one call site)."""
    if algo == "ppo":
        return dict(policy=ZeroResidualActorCritic, learning_rate=cfg.learning_rate, n_steps=cfg.ppo_n_steps,
                    batch_size=cfg.ppo_batch_size, n_epochs=cfg.ppo_n_epochs, gamma=cfg.gamma,
                    gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef, device=cfg.device,
                    policy_kwargs=dict(net_arch=dict(pi=list(cfg.net_arch), vf=list(cfg.net_arch)),
                                       log_std_init=cfg.log_std_init, activation_fn=nn.Tanh))
    if algo == "sac":
        return dict(policy=ZeroResidualSACPolicy, learning_rate=cfg.learning_rate, buffer_size=cfg.sac_buffer_size,
                    batch_size=cfg.sac_batch_size, learning_starts=cfg.sac_learning_starts, tau=cfg.sac_tau,
                    gamma=cfg.gamma, device=cfg.device,
                    policy_kwargs=dict(net_arch=list(cfg.net_arch), log_std_init=cfg.log_std_init))
    raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")


def make_model(algo: str, env, cfg: PolicyConfig | None = None, *, seed: int | None = None, verbose: int = 0):
    """A fresh residual PPO or SAC model on ``env`` (a Gymnasium env or an SB3 VecEnv)."""
    cfg = PolicyConfig() if cfg is None else cfg
    kw = sb3_kwargs(algo, cfg)
    cls = {"ppo": PPO, "sac": SAC}[algo]
    return cls(env=env, seed=seed, verbose=verbose, **kw)


def load_model(path, algo: str | None = None, device: str = "cpu"):
    """Load a saved residual model; ``algo`` (``"ppo"``/``"sac"``) is read from the file if None."""
    from pathlib import Path

    from stable_baselines3.common.save_util import load_from_zip_file

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"policy file not found: {p}")
    if algo is None:
        try:
            data, _, _ = load_from_zip_file(p, device=device, load_data=True)
        except Exception as exc:  # not a zip, truncated, foreign file: SB3 raises several types
            raise ValueError(f"{p} is not a stable-baselines3 model file ({type(exc).__name__}: {exc})") from exc
        cls_ = data.get("policy_class") if isinstance(data, dict) else None
        algo = "sac" if isinstance(cls_, type) and issubclass(cls_, SACPolicy) else "ppo"
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    cls = {"ppo": PPO, "sac": SAC}[algo]
    return cls.load(p, device=device)


def zero_output(model, obs) -> float:
    """Largest |deterministic action| of ``model`` over a batch of observations (0 at init)."""
    with torch.no_grad():
        a, _ = model.predict(obs, deterministic=True)
    return float(abs(a).max())
