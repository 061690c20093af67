"""Compare the zero residual (the generator's own plans) with a trained residual policy on held-out
courses, per physics preset: success rate, crash rate, return, course time, tracking error,
violations; Markdown + JSON.

Held-out courses are ``reset(seed=seed0 + i)``, i < n_episodes; training courses come from the
training envs' own seeded streams. Every difference is paired (the same course for both policies),
with a 95% confidence interval ``1.96 s / sqrt(n)`` of the mean difference. Two verdicts:

- ``target_met`` (per preset): the return difference exceeds its half-width and success does not drop;
- ``user_gain`` (per preset): what a user cares about moved far outside its interval — the crash rate
  at least halved, or success up by 10 points, or the tracking RMS down by 30 %, each with its paired
  difference beyond the half-width; ``no_loss``: neither return nor success significantly lower.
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


#: The metrics compared pairwise (trained - zero residual, per course).
PAIRED = ("return", "success", "crashed", "course_time", "tracking_error")


def compare(zero: list[dict], trained: list[dict]) -> dict:
    """Paired differences (trained - zero) of :data:`PAIRED` and the verdicts (module docstring)."""
    if [e["seed"] for e in zero] != [e["seed"] for e in trained]:
        raise ValueError("compare needs the same courses (seeds) for both policies")
    paired = {}
    for m in PAIRED:
        a, b = np.array([e[m] for e in zero], dtype=float), np.array([e[m] for e in trained], dtype=float)
        mean, ci = _mean_ci(b - a)
        paired[m] = {"zero": float(a.mean()), "trained": float(b.mean()), "diff": mean, "ci95": ci,
                     "significant": bool(math.isfinite(ci) and abs(mean) > ci)}
    r, s, c, t = paired["return"], paired["success"], paired["crashed"], paired["tracking_error"]
    gains = {"crash_rate_halved": bool(c["significant"] and c["diff"] < 0 and c["trained"] <= 0.5 * c["zero"]),
             "success_up_10_points": bool(s["significant"] and s["diff"] >= 0.10),
             "tracking_down_30_percent": bool(t["significant"] and t["diff"] < 0 and t["trained"] <= 0.7 * t["zero"])}
    no_loss = not ((r["significant"] and r["diff"] < 0) or (s["significant"] and s["diff"] < 0))
    return {"paired": paired, "gains": gains, "user_gain": any(gains.values()), "no_loss": bool(no_loss),
            "return_diff_mean": r["diff"], "return_diff_ci95": r["ci95"], "success_zero": s["zero"],
            "success_trained": s["trained"],
            "target_met": bool(math.isfinite(r["ci95"]) and r["diff"] > r["ci95"] and s["trained"] >= s["zero"])}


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

    lines = [f"# Residual policy evaluation ({payload['n_episodes']} held-out courses per preset, seeds "
             f"{payload['seed0']}..{payload['seed0'] + payload['n_episodes'] - 1})", "",
             f"Generator: `{payload['generator']}`; policy: `{payload['policy']}`; environment overrides "
             f"`{payload['env_kwargs']}`. Mean ± 95% CI; paired differences trained − zero residual on the same "
             "courses.", ""]
    for name, res in payload["presets"].items():
        lines += [f"## `{name}`", ""]
        rows = [[pol] + [f"{s[m]['mean']:.4g} ± {s[m]['ci95']:.2g}" for m in METRICS]
                for pol, s in res["summaries"].items()]
        lines += [markdown_table(["policy"] + list(METRICS), rows), ""]
        c = res.get("comparison")
        if c:
            rows = [[m, p["zero"], p["trained"], f"{p['diff']:+.4g} ± {p['ci95']:.2g}", "yes" if p["significant"] else "no"]
                    for m, p in c["paired"].items()]
            lines += [markdown_table(["metric", "zero residual", "trained", "paired diff", "beyond CI"], rows), "",
                      "User-facing gain (crash rate halved / success +10 points / tracking −30 %, beyond the CI): "
                      f"**{'yes' if c['user_gain'] else 'no'}** ({', '.join(k for k, v in c['gains'].items() if v) or 'none'}); "
                      f"no significant loss: **{'yes' if c['no_loss'] else 'no'}**.", ""]
    return "\n".join(lines)


def evaluate(policy_path: str | Path | None, generator="pretrained", *, n_episodes: int = 100, seed0: int = 10_000,
             env_kwargs: dict | None = None, presets=("ideal", "realistic", "windy"), out_dir: str | Path | None = None,
             stem: str = "rl_eval") -> dict:
    """Evaluate the zero residual and (if ``policy_path``) the trained policy on the same courses,
    under each physics preset of ``presets`` (the env's other settings from ``env_kwargs``).

    Returns the payload (also written as ``{stem}.json`` / ``{stem}.md`` under ``out_dir`` if given);
    its ``presets[name]`` hold ``summaries``, ``comparison`` and ``episodes``; the top-level
    ``summaries`` / ``comparison`` are the first preset's.
    """
    import gymnasium

    import se3gym  # noqa: F401  (registers the env)
    from policies.residual import load_model
    from quad_sim import PRESETS
    from se3gym.envs.segment import resolve_generator
    from se3gym.results import machine_info, write_results

    if not isinstance(n_episodes, int) or n_episodes < 1:
        raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    presets = list(presets)
    bad = [p for p in presets if p not in PRESETS]
    if bad or not presets:
        raise ValueError(f"presets must name some of {PRESETS}, got {presets}")
    gen = resolve_generator(generator)
    model = load_model(policy_path) if policy_path is not None else None
    seeds = list(range(seed0, seed0 + n_episodes))
    t0 = time.perf_counter()
    payload = {"generator": str(generator) if not hasattr(generator, "cfg") else "<Generator>",
               "generator_sha256": _sha256(generator),
               "policy": str(policy_path), "n_episodes": n_episodes, "seed0": seed0, "env_kwargs": env_kwargs or {},
               "presets": {}}
    for name in presets:
        env = gymnasium.make("SE3Waypoints-v0", generator=gen, **{**(env_kwargs or {}), "physics": name})
        if model is not None and model.observation_space.shape != env.observation_space.shape:
            raise ValueError(f"{policy_path} takes observations of shape {model.observation_space.shape}, the env gives "
                             f"{env.observation_space.shape}: a policy of another env version (retrain it)")
        episodes = {"zero_residual": run_episodes(env, None, seeds)}
        res = {}
        if model is not None:
            episodes["trained"] = run_episodes(env, model, seeds)
            res["comparison"] = compare(episodes["zero_residual"], episodes["trained"])
        env.close()
        res["summaries"] = {k: summarize(v) for k, v in episodes.items()}
        res["episodes"] = episodes
        payload["presets"][name] = res
    first = payload["presets"][presets[0]]
    payload["summaries"] = first["summaries"]
    if "comparison" in first:
        payload["comparison"] = first["comparison"]
    payload["wall_s"] = time.perf_counter() - t0
    payload["machine"] = machine_info()
    if out_dir is not None:
        write_results(Path(out_dir), stem, payload, _markdown(payload))
    return payload
