"""Nothing lost: the documented commands never touch the shipped ``assets/`` or the committed
``docs/results/`` unless told to, and the command line fails early and clearly."""
import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from se3gym import outputs
from se3gym.cli import main

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(sys.executable).parent / "se3gym"

# The README's "Training, fine-tuning, RL" block and main job, each with tiny settings (the same
# commands and default outputs; only sizes shrink). Run in a scratch copy of assets/ and docs/results/.
README_COMMANDS = [
    "data --out runs/data --n 1 --seed 0 --families W0 --phases RR --workers 1 --no-progress",
    "train --config assets/configs/pretrain.toml --steps 1 --no-progress",
    "finetune stage1 --config assets/configs/finetune_stage1.toml --steps 1 --batch 4 --no-progress",
    "finetune stage2 --config assets/configs/finetune_stage2.toml --steps 1 --batch 4 --no-progress",
    "finetune eval --problems 2 --waypoints --agile-courses 1 --sweep 1 --sweep-courses 1",
    "rl train --config assets/configs/rl_ppo.toml --timesteps 8 --n-envs 2 --n-steps 4 --batch-size 8 --eval-freq 0 "
    "--checkpoint-freq 0 --no-progress",
    "rl curve --run runs/rl",
    "rl eval --episodes 1 --n-waypoints 1",
    "primitives --n 1 --no-rrd",
    "bench env --steps 1",
    "fly --waypoints 1 --seed 0",
]


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_readme_lists_the_commands_tested_here():
    """The commands above are the README's (so the scratch run below covers what a user pastes)."""
    readme = (ROOT / "README.md").read_text()
    for cmd in ("se3gym data --out runs/data", "se3gym train --config assets/configs/pretrain.toml",
                "se3gym finetune stage1 --config assets/configs/finetune_stage1.toml",
                "se3gym finetune stage2 --config assets/configs/finetune_stage2.toml", "se3gym finetune eval",
                "se3gym rl train --config assets/configs/rl_ppo.toml", "se3gym rl eval", "se3gym rl curve --run runs/rl", "se3gym primitives", "se3gym bench"):
        assert cmd in readme, cmd


def test_readme_commands_leave_assets_and_results_unchanged(tmp_path):
    """Each documented command, in a scratch checkout (its own assets/ and docs/results/, found
    through SE3GYM_ASSETS and the working folder): every one succeeds, prints what it wrote, and
    neither folder changes by a byte."""
    scratch = tmp_path / "checkout"
    shutil.copytree(ROOT / "assets", scratch / "assets")
    shutil.copytree(ROOT / "docs" / "results", scratch / "docs" / "results")
    before = {d: _digest(scratch / d) for d in ("assets", "docs/results")}
    driver = (
        "import json, shlex, sys\nfrom se3gym.cli import main\nrcs = []\n"
        "for c in json.loads(sys.argv[1]):\n"
        "    print('>>>', c, flush=True)\n"
        "    rcs.append(main(shlex.split(c)))\n"
        "print('RCS', json.dumps(rcs))\n")
    env = {**os.environ, "SE3GYM_ASSETS": str(scratch / "assets"), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    out = subprocess.run([sys.executable, "-c", driver, json.dumps(README_COMMANDS)], cwd=scratch, env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    rcs = json.loads(out.stdout.strip().splitlines()[-1].removeprefix("RCS "))
    assert rcs == [0] * len(README_COMMANDS), list(zip(README_COMMANDS, rcs))
    after = {d: _digest(scratch / d) for d in ("assets", "docs/results")}
    assert after == before
    # every command said what it wrote, and all of it went under runs/ (or flight.rrd)
    blocks = out.stdout.split(">>> ")[1:]
    for cmd, block in zip(README_COMMANDS, blocks):
        written = [line.removeprefix("wrote ").split(" (")[0] for line in block.splitlines()
                   if line.startswith("wrote ")]
        assert written, f"{cmd!r} printed no 'wrote' line"
        for w in written:
            p = (scratch / w).resolve()
            assert p.exists() and (scratch / "runs" in p.parents or p == scratch / "flight.rrd"), (cmd, w)
    assert (scratch / "runs" / "pretrain" / "generator.pt").is_file()
    assert (scratch / "runs" / "rl_eval" / "rl_eval.json").is_file()


def test_rl_eval_compares_the_shipped_policy_by_default(tmp_path, monkeypatch):
    from policies import cli as rl_cli

    seen = {}

    def fake_evaluate(policy, generator, **kw):  # records what the command would evaluate
        seen.update(policy=policy, out=kw["out_dir"])
        return {"n_episodes": 1, "presets": {}}

    monkeypatch.setattr("policies.evaluate.evaluate", fake_evaluate)
    monkeypatch.chdir(tmp_path)
    assert main(["rl", "eval", "--episodes", "1"]) == 0
    assert Path(seen["policy"]) == Path(outputs.protected_roots()[0]) / rl_cli.SHIPPED_POLICY
    assert seen["out"] == "runs/rl_eval"
    assert main(["rl", "eval", "--policy", "none"]) == 0 and seen["policy"] is None


def test_protected_outputs_need_force(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    res = tmp_path / "docs" / "results"
    res.mkdir(parents=True)
    (res / "finetune.md").write_text("committed\n")
    (res / "other.md").write_text("committed\n")
    with pytest.raises(outputs.OutputError, match="protected and already holds finetune.md"):
        outputs.check_dir(res, stems=["finetune"])
    outputs.check_dir(res, stems=["flight"])  # a new file may be written there by explicit path
    outputs.check_dir(res, stems=["finetune"], force=True)
    with pytest.raises(outputs.OutputError, match="would replace a shipped or committed file"):
        outputs.check_file(res / "other.md")
    outputs.check_file(res / "new.md")
    outputs.check_file(tmp_path / "runs" / "x" / "y.json")  # outside: anything goes
    assert main(["finetune", "eval", "--out-dir", "docs/results", "--problems", "2"]) == 2
    assert "pass --force" in capsys.readouterr().err
    assert (res / "finetune.md").read_text() == "committed\n"
    assert main(["train", "--config", str(ROOT / "assets/configs/tiny.toml"),
                 "--export", str(outputs.protected_roots()[0] / "generator.pt"), "--steps", "1"]) == 2
    assert "would replace a shipped or committed file" in capsys.readouterr().err


def test_output_paths_are_checked_before_the_work(tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    assert main(["fly", "--rrd", str(blocker / "flight.rrd"), "--waypoints", "1"]) == 2
    err = capsys.readouterr()
    assert "afile is a file, not a folder" in err.err and "waypoints reached" not in err.out
    assert main(["fly", "--no-rrd", "--png", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main(["bench", "flight", "--out", str(blocker)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("argv, msg", [
    (["fly", "--waypoints", "0"], "--waypoints: must be in 1..64, got 0"),
    (["fly", "--waypoints", "10000"], "--waypoints: must be in 1..64, got 10000"),
    (["fly", "--seed", "-3"], "--seed: must be >= 0"),
    (["fly", "--waypoints", "four"], "expected an integer"),
    (["rl", "train", "--timesteps", "0"], "--timesteps: must be >= 1"),
    (["rl", "eval", "--episodes", "-1"], "--episodes: must be >= 1"),
    (["primitives", "--n", "0"], "--n: must be in 1..4096"),
    (["data", "--out", "x", "--n", "2", "--families", "W0,W9"], "W9: expected names from"),
])
def test_bad_arguments_exit_2_with_a_message(argv, msg, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and msg in capsys.readouterr().err


def test_fly_replan_fraction_is_checked(capsys):
    assert main(["fly", "--replan", "1.5", "--no-rrd"]) == 2
    assert "--replan must be a fraction in (0, 1)" in capsys.readouterr().err


def test_one_list_syntax_for_families():
    from se3gym.bench.methods import build_parser as methods_parser, parse_list
    from se3gym.cli import flat
    from se3gym.data_cli import build_parser as data_parser
    from se3gym.generator.data import FAMILIES

    for build, get in ((data_parser, lambda a: flat(a.families)),
                       (methods_parser, lambda a: parse_list(a.families, list(FAMILIES), "families"))):
        p = argparse.ArgumentParser()
        build(p)
        base = ["--out", "x", "--n", "2"]
        comma, space = p.parse_args(base + ["--families", "W0,WB"]), p.parse_args(base + ["--families", "W0", "WB"])
        assert get(comma) == get(space) == ["W0", "WB"]
        assert get(p.parse_args(base)) == list(FAMILIES)


def test_help_shows_defaults(capsys):
    for argv, needle in ((["rl", "train", "--help"], "(default 10000;"), (["rl", "eval", "--help"], "(default: 100)"),
                         (["fly", "--help"], "(default: flight.rrd)"), (["bench", "flight", "--help"], "runs/bench"),
                         (["finetune", "eval", "--help"], "runs/finetune_eval")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
        assert needle in " ".join(capsys.readouterr().out.split()), argv


def test_python_m_se3gym():
    out = subprocess.run([sys.executable, "-m", "se3gym", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "fly" in out.stdout and "finetune" in out.stdout
    out = subprocess.run([sys.executable, "-m", "se3gym", "fly", "--waypoints", "0"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "--waypoints" in out.stderr


def test_progress_bar_counts_the_steps_that_run():
    from policies.residual import PolicyConfig
    from policies.train import TrainConfig, effective_timesteps

    pol = PolicyConfig()
    assert effective_timesteps(TrainConfig(timesteps=300), pol) == 384  # the "384/300" bar: PPO's rollouts of 128
    assert effective_timesteps(TrainConfig(timesteps=256), pol) == 256
    assert effective_timesteps(TrainConfig(timesteps=300, n_envs=2), pol) == 512
    assert effective_timesteps(TrainConfig(algo="sac", timesteps=301, n_envs=2), pol) == 302


def test_refinement_that_stops_short_warns_once_per_call():
    sys.path.insert(0, str(ROOT / "tests" / "envs"))
    from _env_helpers import tiny_generator

    from se3gym.generator import RefinementWarning
    from se3gym.generator.data import sample_problems

    gen = tiny_generator()
    ps = sample_problems("WC", "MM", 6, dtype=torch.float64, seed=3) if "seed" in \
        sample_problems.__code__.co_varnames else sample_problems("WC", "MM", 6, dtype=torch.float64)
    bd, W = ps.boundary(), ps.W
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        _, info = gen.plan(bd, W, refine=True, max_iter=1, return_info=True)
    ref = [w for w in got if issubclass(w.category, RefinementWarning)]
    n_bad = int((~info.converged).sum())
    assert n_bad > 0 and len(ref) == 1 and f"{n_bad} of 6 refined plans" in str(ref[0].message)
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        gen.plan(bd, W, refine=True, max_iter=1, warn=False)
        gen.plan(bd, W, refine=False)
    assert not [w for w in got if issubclass(w.category, RefinementWarning)]
    assert np.all(np.isfinite(info.pose_error.numpy()))
