"""Residual policies: zero output at init, tiny PPO/SAC learn runs, save/load, the rl CLI, evaluation."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "envs"))
from _env_helpers import tiny_checkpoint, tiny_generator  # noqa: E402

from policies.evaluate import compare, summarize  # noqa: E402
from policies.residual import PolicyConfig, load_model, make_model, sb3_kwargs  # noqa: E402
from se3gym.cli import main  # noqa: E402
from se3gym.envs.waypoints import SE3WaypointsEnv  # noqa: E402

SMALL = PolicyConfig(net_arch=(16, 16), ppo_n_steps=32, ppo_batch_size=16, ppo_n_epochs=2, sac_learning_starts=8,
                     sac_batch_size=8, sac_buffer_size=256)


@pytest.fixture(scope="module")
def env():
    return SE3WaypointsEnv(generator=tiny_generator(), n_waypoints=1, leg=(0.1, 0.15))  # short segments: fast


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("gen"))


def _obs(env, n=16):
    rng = np.random.default_rng(0)
    return rng.uniform(-5, 5, (n,) + env.observation_space.shape).astype(np.float32)


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_residual_is_zero_at_init(env, algo):
    model = make_model(algo, env, SMALL, seed=0)
    a, _ = model.predict(_obs(env), deterministic=True)
    np.testing.assert_array_equal(a, 0.0)
    # stochastic actions explore around zero
    s, _ = model.predict(_obs(env), deterministic=False)
    assert np.abs(s).max() > 0


def test_tiny_ppo_learn_save_load(env, tmp_path):
    model = make_model("ppo", env, SMALL, seed=0)
    model.learn(total_timesteps=128)
    obs = _obs(env)
    a, _ = model.predict(obs, deterministic=True)
    assert np.abs(a).max() > 0  # training moved the residual off zero
    path = tmp_path / "ppo.zip"
    model.save(path)
    b, _ = load_model(path).predict(obs, deterministic=True)
    np.testing.assert_array_equal(a, b)


def test_tiny_sac_learn_save_load(env, tmp_path):
    model = make_model("sac", env, SMALL, seed=0)
    obs = _obs(env, 4)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], 0.0)  # the zero residual at init
    model.learn(total_timesteps=24)
    a, _ = model.predict(obs, deterministic=True)
    assert model.num_timesteps == 24 and model.replay_buffer.size() == 24
    assert model._n_updates > 0 and np.abs(a).max() > 0  # gradient steps after learning_starts moved it off zero
    assert a.shape == (4,) + env.action_space.shape and np.all(np.abs(a) <= 1.0)
    model.save(tmp_path / "sac.zip")
    b, _ = load_model(tmp_path / "sac.zip").predict(obs, deterministic=True)
    np.testing.assert_array_equal(a, b)


def test_config_and_kwargs():
    with pytest.raises(ValueError, match="algo"):
        sb3_kwargs("dqn", PolicyConfig())
    with pytest.raises(ValueError, match="gamma"):
        PolicyConfig(gamma=1.5)
    kw = sb3_kwargs("ppo", PolicyConfig(ppo_n_steps=7))
    assert kw["n_steps"] == 7 and kw["policy_kwargs"]["log_std_init"] == PolicyConfig().log_std_init


def test_load_model_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "none.zip")
    bad = tmp_path / "bad.zip"
    bad.write_text("not a zip")
    with pytest.raises(ValueError, match="stable-baselines3"):
        load_model(bad)


@pytest.mark.parametrize("action", ["train", "eval"])
def test_rl_help(action, capsys):
    with pytest.raises(SystemExit) as e:
        main(["rl", action, "--help"])
    assert e.value.code == 0
    assert "--generator" in capsys.readouterr().out


def _ep(i, **kw):
    return {"seed": i, "return": 1.0, "success": 1.0, "crashed": 0.0, "course_time": 3.0, "tracking_error": 0.02, **kw}


def test_compare_and_summary():
    zero = [_ep(i, **{"return": 1.0 + 0.1 * i}) for i in range(4)]
    trained = [_ep(i, **{"return": 2.0 + 0.1 * i}) for i in range(4)]
    c = compare(zero, trained)
    assert c["return_diff_mean"] == pytest.approx(1.0) and c["return_diff_ci95"] == pytest.approx(0.0, abs=1e-12)
    assert c["target_met"] and c["no_loss"] and not c["user_gain"]  # more return, nothing a user sees
    worse = [dict(e, success=0.0) for e in trained]
    assert not compare(zero, worse)["target_met"] and not compare(zero, worse)["no_loss"]
    # the user-facing gains, each beyond its paired interval: crash rate halved, success +10 points, tracking -30 %
    n = 40
    crashy = [_ep(i, crashed=float(i % 2), success=float(1 - i % 2)) for i in range(n)]
    safer = [_ep(i, crashed=float(i % 4 == 1), success=float(i % 4 != 1)) for i in range(n)]  # half of those crash
    g = compare(crashy, safer)
    assert g["gains"]["crash_rate_halved"] and g["gains"]["success_up_10_points"] and g["user_gain"]
    assert g["paired"]["crashed"]["diff"] == pytest.approx(-0.25)
    tracked = compare([_ep(i, tracking_error=0.02 + 1e-3 * (i % 3)) for i in range(n)],
                      [_ep(i, tracking_error=0.01 + 1e-3 * (i % 3)) for i in range(n)])
    assert tracked["gains"] == {"crash_rate_halved": False, "success_up_10_points": False, "tracking_down_30_percent": True}
    noisy = compare(crashy, [_ep(i, crashed=float(i % 2 == 1 and i % 3 != 0)) for i in range(n)])
    assert not noisy["gains"]["crash_rate_halved"]  # a smaller drop than half
    with pytest.raises(ValueError, match="same courses"):
        compare(zero, trained[::-1])
    metrics = ("return", "success", "course_time", "tracking_error", "violation", "waypoints_reached", "crashed")
    eps = [{m: float(i) for m in metrics} for i in range(3)]
    s = summarize(eps)
    assert s["return"]["mean"] == pytest.approx(1.0)
    assert s["return"]["ci95"] == pytest.approx(1.96 * 1.0 / np.sqrt(3))


def test_rl_train_and_eval_cli(ckpt, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["rl", "train", "--algo", "ppo", "--timesteps", "32", "--generator", str(ckpt), "--n-waypoints", "1",
               "--eval-freq", "16", "--eval-episodes", "1", "--checkpoint-freq", "16", "--out", str(out),
               "--no-progress", "--n-steps", "16", "--batch-size", "16"])
    assert rc == 0
    model = out / "ppo_final.zip"
    assert model.exists() and (out / "best_model.zip").exists() and list((out / "checkpoints").glob("*.zip"))
    import csv

    rows = list(csv.DictReader((out / "logs" / "progress.csv").open()))  # a record of the training
    assert rows[-1]["time/total_timesteps"] == "32"
    assert any(r.get("eval/mean_reward") for r in rows) and any(r.get("train/loss") for r in rows)
    assert list((out / "monitor").glob("*.monitor.csv")) and (out / "eval" / "evaluations.npz").exists()
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["model"] == str(model)
    # the learning curve from the run's own records, with success and crash rate per episode
    png = tmp_path / "curve.png"
    assert main(["rl", "curve", "--run", str(out), "--out", str(png), "--window", "2"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from policies.curve import load_episodes

    ep = load_episodes(out)
    assert len(ep["return"]) > 0 and np.isfinite(ep["crashed"]).all() and set(np.unique(ep["success"])) <= {0.0, 1.0}
    # fine-tuning continues the saved model
    rc = main(["rl", "train", "--timesteps", "16", "--generator", str(ckpt), "--n-waypoints", "1", "--eval-freq", "0",
               "--checkpoint-freq", "0", "--out", str(tmp_path / "ft"), "--no-progress", "--n-steps", "16",
               "--batch-size", "16", "--init", str(model)])
    assert rc == 0 and load_model(tmp_path / "ft" / "ppo_final.zip").num_timesteps == 32 + 16
    res = tmp_path / "res"
    rc = main(["rl", "eval", "--policy", str(model), "--generator", str(ckpt), "--episodes", "2", "--n-waypoints", "1",
               "--physics", "ideal,windy", "--out", str(res)])
    assert rc == 0
    payload = json.loads((res / "rl_eval.json").read_text())
    assert set(payload["presets"]) == {"ideal", "windy"} and set(payload["summaries"]) == {"zero_residual", "trained"}
    for res_ in payload["presets"].values():
        assert len(res_["episodes"]["trained"]) == 2 and set(res_["comparison"]["paired"]) == {
            "return", "success", "crashed", "course_time", "tracking_error"}
    md = (res / "rl_eval.md").read_text()
    assert "## `windy`" in md and "User-facing gain" in md
    # the card is written from those files
    assets = tmp_path / "assets"
    assert main(["rl", "card", "--model", str(model), "--eval", str(res / "rl_eval.json"), "--out", str(assets)]) == 0
    card = (assets / "POLICY.md").read_text()
    diff = payload["presets"]["windy"]["comparison"]["paired"]["return"]["diff"]
    assert (assets / "policy_ppo.zip").exists() and f"{diff:+.4g}" in card and "### `windy`" in card
    assert main(["rl", "card", "--model", str(out / "best_model.zip"), "--eval", str(res / "rl_eval.json"),
                 "--out", str(assets)]) == 2  # the evaluation is of another model


def test_rl_configs_load_and_refuse_unknown_keys(tmp_path):
    from policies.train import load_config

    for name, algo in (("rl_ppo.toml", "ppo"), ("rl_sac.toml", "sac")):
        cfg, pol = load_config(f"assets/configs/{name}")
        assert cfg.algo == algo and cfg.vec_env == "batched" and cfg.n_envs > 1 and pol.net_arch == (64, 64)
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nalgo = 'ppo'\nspeed = 3\n")
    with pytest.raises(ValueError, match=r"unknown \[train\] keys \['speed'\]"):
        load_config(bad)
    bad.write_text("[trainer]\n")
    with pytest.raises(ValueError, match="unknown tables"):
        load_config(bad)
    bad.write_text("[env]\nagility = 2.0\n[train]\ntimesteps = 5\n")
    cfg, _ = load_config(bad)
    assert cfg.env == {"agility": 2.0} and cfg.timesteps == 5
    with pytest.raises(FileNotFoundError, match="RL config not found"):
        load_config(tmp_path / "missing.toml")


def test_rl_train_from_a_config_with_flag_overrides(ckpt, tmp_path):
    conf = tmp_path / "tiny_rl.toml"
    conf.write_text("[train]\nalgo = 'ppo'\ntimesteps = 1000\nn_envs = 2\neval_freq = 0\ncheckpoint_freq = 0\n"
                    "[policy]\nppo_n_steps = 4\nppo_batch_size = 8\n[env]\nn_waypoints = 1\n")
    out = tmp_path / "run"
    assert main(["rl", "train", "--config", str(conf), "--timesteps", "8", "--generator", str(ckpt), "--out", str(out),
                 "--no-progress"]) == 0
    saved = json.loads((out / "train_config.json").read_text())
    assert saved["train"]["timesteps"] == 8 and saved["train"]["n_envs"] == 2 and saved["policy"]["ppo_n_steps"] == 4
    assert saved["train"]["env"] == {"n_waypoints": 1} and saved["effective_timesteps"] == 8


def test_tensorboard_logging_needs_its_package():
    import importlib.util

    from policies.train import TrainConfig

    if importlib.util.find_spec("tensorboard") is None:
        with pytest.raises(ValueError, match="pip install tensorboard"):
            TrainConfig(tensorboard=True)
    else:
        assert TrainConfig(tensorboard=True).tensorboard


@pytest.mark.slow
def test_the_shipped_recipe_learns(tmp_path):
    """The shipped policy's recipe (assets/configs/rl_ppo.toml: 64 batched lanes on the default agile,
    realistic task), cut to 24k segments (~3 min here): the training episodes' crash rate falls and
    their return rises between the first and the last 1000 episodes (the full run: docs/results/rl_curve.png)."""
    from policies.curve import load_episodes

    out = tmp_path / "run"
    assert main(["rl", "train", "--config", "assets/configs/rl_ppo.toml", "--timesteps", "24576", "--eval-freq", "0",
                 "--checkpoint-freq", "0", "--out", str(out), "--no-progress"]) == 0
    ep = load_episodes(out)
    first, last = slice(0, 1000), slice(-1000, None)
    assert ep["crashed"][last].mean() < ep["crashed"][first].mean() - 0.03
    assert ep["return"][last].mean() > ep["return"][first].mean() + 0.5


def test_the_sac_config_trains_on_the_batched_lanes(ckpt, tmp_path):
    """assets/configs/rl_sac.toml with a tiny budget: SAC on the batched vector env (its learning
    starts after 1024 steps, so this checks the wiring and the records)."""
    out = tmp_path / "sac"
    assert main(["rl", "train", "--config", "assets/configs/rl_sac.toml", "--timesteps", "64", "--n-envs", "4",
                 "--generator", str(ckpt), "--n-waypoints", "1", "--eval-freq", "0", "--checkpoint-freq", "32",
                 "--out", str(out), "--no-progress"]) == 0
    model = load_model(out / "sac_final.zip")
    assert type(model).__name__ == "SAC" and model.num_timesteps == 64
    assert list((out / "checkpoints").glob("sac_*_steps.zip")) and not list((out / "checkpoints").glob("*.partial.zip"))
