"""Compare the zero residual (the generator's own plans) with a trained residual policy on held-out
courses: success rate, return, course time, tracking error, violations; Markdown + JSON.

Held-out courses are ``reset(seed=seed0 + i)``, i < n_episodes; training courses come from the
training envs' own seeded streams. The return difference is paired (same course for both), with a
95% confidence interval ``1.96 s / sqrt(n)`` of the mean difference; the target is met when the mean
difference exceeds that half-width and the success rate does not drop.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

__all__ = ["compare", "evaluate", "run_episodes", "summarize"]

METRICS = ("return", "success", "course_time", "tracking_error", "violation", "waypoints_reached", "crashed")


def run_episodes(env, policy, seeds) -> list[dict]:
    """Episodes of ``env`` (an SE3Waypoints env; it truncates itself) on ``seeds``; ``policy`` an SB3 model
    (deterministic) or None for the zero residual. One dict per episode."""
    out = []
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    for s in seeds:
        obs, info = env.reset(seed=int(s))
        ret, viol, rms, done, steps = 0.0, 0.0, [], False, 0
        while not done:
            a = zero if policy is None else policy.predict(obs, deterministic=True)[0]
            obs, r, term, trunc, info = env.step(a)
            ret += r
            viol += info["violation"]
            rms.append(info["rms_tracking_error"])
            steps += 1
            done = term or trunc
        out.append({"seed": int(s), "return": ret, "success": float(info["is_success"]),
                    "course_time": info["course_time"], "tracking_error": float(np.mean(rms)),
                    "violation": viol, "waypoints_reached": info["waypoint"], "crashed": float(info["crashed"]),
                    "crash_reason": info["crash_reason"], "steps": steps})
    return out


def _mean_ci(x) -> tuple[float, float]:
    x = np.asarray(x, dtype=float)
    if len(x) < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), float(1.96 * x.std(ddof=1) / math.sqrt(len(x)))


def summarize(episodes: list[dict]) -> dict:
    """metric -> {"mean", "ci95"} over episodes."""
    return {m: dict(zip(("mean", "ci95"), _mean_ci([e[m] for e in episodes]))) for m in METRICS}


def compare(zero: list[dict], trained: list[dict]) -> dict:
    """Paired return difference (trained - zero) and the target check."""
    if [e["seed"] for e in zero] != [e["seed"] for e in trained]:
        raise ValueError("compare needs the same courses (seeds) for both policies")
    d = np.array([b["return"] - a["return"] for a, b in zip(zero, trained)])
    mean, ci = _mean_ci(d)
    s0 = float(np.mean([e["success"] for e in zero]))
    s1 = float(np.mean([e["success"] for e in trained]))
    return {"return_diff_mean": mean, "return_diff_ci95": ci, "success_zero": s0, "success_trained": s1,
            "target_met": bool(math.isfinite(ci) and mean > ci and s1 >= s0)}


def _sha256(generator) -> str | None:
    """SHA-256 of the generator checkpoint file (by name or path), None for an in-memory model."""
    import hashlib

    from se3gym.envs.segment import CHECKPOINTS
    from se3gym.paths import ASSETS

    if not isinstance(generator, (str, Path)):
        return None
    p = ASSETS / CHECKPOINTS[str(generator)] if str(generator) in CHECKPOINTS else Path(generator)
    return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None


def _markdown(payload: dict) -> str:
    from se3gym.results import markdown_table

    rows = []
    for name in payload["summaries"]:
        s = payload["summaries"][name]
        rows.append([name] + [f"{s[m]['mean']:.4g} ± {s[m]['ci95']:.2g}" for m in METRICS])
    c = payload.get("comparison")
    lines = [f"# Residual policy evaluation ({payload['n_episodes']} held-out courses, seeds "
             f"{payload['seed0']}..{payload['seed0'] + payload['n_episodes'] - 1})", "",
             f"Generator: `{payload['generator']}`; policy: `{payload['policy']}`. Mean ± 95% CI.", "",
             markdown_table(["policy"] + list(METRICS), rows), ""]
    if c:
        lines += [f"Paired return difference (trained − zero): {c['return_diff_mean']:.4g} ± "
                  f"{c['return_diff_ci95']:.2g}; success {c['success_zero']:.2f} → {c['success_trained']:.2f}; "
                  f"target met: **{c['target_met']}**."]
    return "\n".join(lines)


def evaluate(policy_path: str | Path | None, generator="pretrained", *, n_episodes: int = 50, seed0: int = 10_000,
             env_kwargs: dict | None = None, out_dir: str | Path | None = None, stem: str = "rl_eval") -> dict:
    """Evaluate the zero residual and (if ``policy_path``) the trained policy on the same courses.

    Returns the payload (also written as ``{stem}.json`` / ``{stem}.md`` under ``out_dir`` if given).
    """
    import gymnasium

    import se3gym  # noqa: F401  (registers the env)
    from policies.residual import load_model
    from se3gym.results import machine_info, write_results
    from se3gym.envs.segment import resolve_generator

    if not isinstance(n_episodes, int) or n_episodes < 1:
        raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    gen = resolve_generator(generator)
    env = gymnasium.make("SE3Waypoints-v0", generator=gen, **(env_kwargs or {}))
    seeds = list(range(seed0, seed0 + n_episodes))
    t0 = time.perf_counter()
    zero = run_episodes(env, None, seeds)
    episodes = {"zero_residual": zero}
    payload = {"generator": str(generator) if not hasattr(generator, "cfg") else "<Generator>",
               "generator_sha256": _sha256(generator),
               "policy": str(policy_path), "n_episodes": n_episodes, "seed0": seed0, "env_kwargs": env_kwargs or {}}
    if policy_path is not None:
        model = load_model(policy_path)
        episodes["trained"] = run_episodes(env, model, seeds)
        payload["comparison"] = compare(zero, episodes["trained"])
    env.close()
    payload["summaries"] = {k: summarize(v) for k, v in episodes.items()}
    payload["episodes"] = episodes
    payload["wall_s"] = time.perf_counter() - t0
    payload["machine"] = machine_info()
    if out_dir is not None:
        write_results(Path(out_dir), stem, payload, _markdown(payload))
    return payload
