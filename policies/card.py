"""The policy card: ``se3gym rl card`` copies a trained model into ``assets/`` and writes its card
(``POLICY.md``) from the run's ``train_config.json`` and an ``rl_eval.json`` of ``se3gym rl eval`` —
every figure on the card is read from those files, none is typed by hand."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from policies.evaluate import METRICS


def _load(path: Path, what: str) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from None


def card_markdown(model_name: str, train: dict, ev: dict, num_timesteps: int | None = None,
                  note: str | None = None) -> str:
    """The card text from a ``train_config.json`` dict, an ``rl_eval.json`` dict, the model's own
    step count and an optional free-text note."""
    from se3gym.results import markdown_table

    t, p = train["train"], train["policy"]
    presets = ev.get("presets") or {"(env default)": {"summaries": ev["summaries"], "comparison": ev.get("comparison")}}
    if any(not res.get("comparison") for res in presets.values()):
        raise ValueError("the evaluation has no trained policy in it (run 'se3gym rl eval --policy ...')")
    ev_lines = []
    for name, res in presets.items():
        c = res["comparison"]
        rows = [[pol] + [f"{s[m]['mean']:.4g} ± {s[m]['ci95']:.2g}" for m in METRICS] for pol, s in res["summaries"].items()]
        ev_lines += [f"### `{name}`", "", markdown_table(["policy"] + list(METRICS), rows), ""]
        if "paired" in c:
            prow = [[m, q["zero"], q["trained"], f"{q['diff']:+.4g} ± {q['ci95']:.2g}"] for m, q in c["paired"].items()]
            ev_lines += [markdown_table(["metric", "zero residual", "trained", "paired diff"], prow), "",
                         f"User-facing gain: **{'yes' if c['user_gain'] else 'no'}** "
                         f"({', '.join(k for k, v in c['gains'].items() if v) or 'none'}); no significant loss: "
                         f"**{'yes' if c['no_loss'] else 'no'}**.", ""]
        else:
            ev_lines += [f"Paired return difference (trained − zero residual): **{c['return_diff_mean']:.4g} ± "
                         f"{c['return_diff_ci95']:.2g}**; success rate {c['success_zero']:.2f} → "
                         f"{c['success_trained']:.2f}.", ""]
    physics = ",".join(presets) if ev.get("presets") else "ideal"
    return "\n".join([
        f"# Residual policy card: `{model_name}`", "",
        f"A stable-baselines3 {t['algo'].upper()} policy that adds residuals to the trajectory generator's "
        "plans in `SE3Waypoints-v0` (free coefficients c_f and raw duration tau of each segment). "
        "Its output starts at zero, so before training it flies exactly the generator's plans.", "",
        "## Training", "",
        f"- generator: `{t['generator']}`; algorithm: {t['algo']}; the model has trained for "
        f"{num_timesteps if num_timesteps is not None else '?'} segments in all (its last run asked for "
        f"{t['timesteps']}); envs: {t['n_envs']} ({t.get('vec_env', 'subproc')}); seed: {t['seed']}"
        + (f"; that run continued from `{t['init']}`" if t.get("init") else ""),
        f"- environment overrides: `{json.dumps(t['env'])}` (defaults: `WaypointsConfig`)",
        f"- policy: net_arch {p['net_arch']}, log_std_init {p['log_std_init']}, learning_rate "
        f"{p['learning_rate']}, gamma {p['gamma']}, PPO n_steps {p['ppo_n_steps']}, batch {p['ppo_batch_size']}, "
        f"epochs {p['ppo_n_epochs']}", "",
        f"## Evaluation ({ev['n_episodes']} held-out courses per preset, seeds {ev['seed0']}.."
        f"{ev['seed0'] + ev['n_episodes'] - 1})",
        "", f"Generator `{ev['generator']}` (sha256 `{ev.get('generator_sha256')}`); environment overrides "
        f"`{json.dumps(ev.get('env_kwargs', {}))}`. Mean ± 95% confidence half-width; paired differences on the "
        "same courses.", "", *ev_lines,
        "## Use and limits", "",
        "- Only meaningful with the generator it was trained with: its observation contains that generator's "
        "proposal, so a different checkpoint (e.g. a fine-tuned stage) needs its own policy.",
        "- Reproduce: `se3gym rl eval --policy assets/" + model_name + f" --generator {ev['generator']} "
        f"--episodes {ev['n_episodes']} --seed0 {ev['seed0']} --physics {physics}`.",
    ] + (["", "## Notes", "", note] if note else []))


def write_card(model: str | Path, eval_json: str | Path, out_dir: str | Path | None = None,
               name: str = "policy_ppo.zip", note: str | None = None) -> tuple[Path, Path]:
    """Copy ``model`` to ``out_dir/name`` and write ``out_dir/POLICY.md``; ``train_config.json`` is
    looked up next to the model (or one folder up, for checkpoints). Returns both paths."""
    from se3gym._io import atomic_write_text
    from se3gym.paths import ASSETS

    model = Path(model)
    if not model.is_file():
        raise FileNotFoundError(f"policy file not found: {model}")
    cfg = next((d / "train_config.json" for d in (model.parent, model.parent.parent)
                if (d / "train_config.json").is_file()), model.parent / "train_config.json")
    train = _load(cfg, "train_config.json of the run")
    ev = _load(Path(eval_json), "evaluation JSON")
    if Path(ev.get("policy", "")).resolve() != model.resolve():
        raise ValueError(f"{eval_json} evaluates {ev.get('policy')!r}, not {str(model)!r}: evaluate this model first")
    from stable_baselines3.common.save_util import load_from_zip_file

    data, _, _ = load_from_zip_file(model, device="cpu", load_data=True)
    steps = int(data["num_timesteps"]) if isinstance(data, dict) and "num_timesteps" in data else None
    out = Path(ASSETS if out_dir is None else out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dst = out / name
    shutil.copyfile(model, dst)
    card = out / "POLICY.md"
    atomic_write_text(card, card_markdown(name, train, ev, steps, note) + "\n")
    return dst, card
