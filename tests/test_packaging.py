"""se3gym installs like a package: the wheel holds every package and every shipped asset, and a
regular (non-editable) install flies from any folder."""
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tracked_assets() -> list[str]:
    out = subprocess.run(["git", "ls-files", "assets"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0 or not out.stdout.strip():  # not a git checkout: the folder as it is
        return sorted(str(p.relative_to(ROOT)) for p in (ROOT / "assets").rglob("*")
                      if p.is_file() and "__pycache__" not in p.parts)
    return sorted(out.stdout.split())


def _source_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 0, "the packaging tests run in a git checkout"
    return [f for f in out.stdout.split() if (ROOT / f).is_file()]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built from a copy of the checkout's files (setuptools would otherwise walk .venv)."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for f in _source_files():
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, src / f)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(out), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("se3gym-*.whl")
    return whl


def test_every_package_is_listed():
    """pyproject's explicit package list names every folder of the four packages with an __init__.py."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in ("se3gym", "quad_sim", "finetune", "policies")
             for p in (ROOT / top).rglob("__init__.py")}
    assert found | {"se3gym_assets"} == listed


def test_wheel_holds_every_asset_and_module(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for rel in _tracked_assets():  # assets/X -> se3gym_assets/X
        assert "se3gym_assets/" + rel.removeprefix("assets/") in names, rel
    # what the code loads by name is among them
    from policies.cli import SHIPPED_POLICY
    from quad_sim import constants
    from se3gym.envs.segment import CHECKPOINTS

    for name in [*CHECKPOINTS.values(), constants.MODEL_FILE, SHIPPED_POLICY, "configs/finetune_stage1.toml",
                 "configs/finetune_stage2.toml", "configs/pretrain.toml"]:
        assert f"se3gym_assets/{name}" in names, name
    for top in ("se3gym", "quad_sim", "finetune", "policies"):
        for py in (ROOT / top).rglob("*.py"):
            assert str(py.relative_to(ROOT)) in names, py
    assert not any(n.startswith(("tests/", "docs/", "assets/")) for n in names)  # no stray top-level folders


def test_assets_found_through_importlib_resources():
    from importlib import resources

    from se3gym import paths

    if "SE3GYM_ASSETS" not in os.environ:
        assert paths.ASSETS == Path(str(resources.files("se3gym_assets")))
    assert paths.resolve("assets/configs/pretrain.toml") == paths.ASSETS / "configs" / "pretrain.toml" \
        or Path("assets/configs/pretrain.toml").exists()
    assert paths.resolve("nowhere/x.pt") == Path("nowhere/x.pt")


@pytest.mark.slow
def test_wheel_install_flies_from_any_folder(wheel, tmp_path):
    """A fresh virtualenv with the wheel installed (its dependencies from this environment), used from
    an empty folder: ``se3gym fly``, ``se3gym rl eval`` and ``gymnasium.make`` find the shipped assets."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    site = Path(subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")  # torch & co. without a download
    r = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("SE3GYM_ASSETS", "PYTHONPATH")}
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")

    def run(*cmd):
        out = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=900)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
        return out.stdout

    code = ("import se3gym, gymnasium, se3gym.paths as p\nassert 'site-packages' in str(p.ASSETS), p.ASSETS\n"
            "env = gymnasium.make('SE3Waypoints-v0')\nenv.reset(seed=0)\nprint('ok')")
    assert run(str(venv / "bin" / "python"), "-c", code).strip().endswith("ok")
    assert "waypoints reached" in run(str(venv / "bin" / "se3gym"), "fly", "--waypoints", "2", "--no-rrd")
    run(str(venv / "bin" / "se3gym"), "rl", "eval", "--episodes", "1", "--n-waypoints", "1")
    assert (work / "runs" / "rl_eval" / "rl_eval.json").is_file()


def test_gymnasium_finds_the_env_without_an_import_of_se3gym(tmp_path):
    """Gymnasium 1.x loads no entry-point plugins, so ``"se3gym:SE3Waypoints-v0"`` (which imports the
    package) is the way without ``import se3gym``; after the import the plain id works for
    ``make`` and ``make_vec``."""
    code = ("import sys, gymnasium\nassert 'se3gym' not in sys.modules\n"
            "env = gymnasium.make('se3gym:SE3Waypoints-v0', n_waypoints=1)\n"
            "assert 'se3gym' in sys.modules and env.spec.id == 'SE3Waypoints-v0'\n"
            "v = gymnasium.make_vec('SE3Waypoints-v0', num_envs=2, vectorization_mode='sync', n_waypoints=1)\n"
            "obs, _ = v.reset(seed=0)\nassert obs.shape[0] == 2\nprint('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")
