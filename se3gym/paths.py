"""Where the shipped assets live (MJCF model, checkpoints, policy, configs).

They are the package data of ``se3gym_assets`` (the checkout's ``assets/`` folder, installed as that
package by every install: wheel, sdist or editable), found with ``importlib.resources``. The
``SE3GYM_ASSETS`` environment variable points somewhere else instead (a scratch copy, a newer set).
"""
from __future__ import annotations

import os
from importlib import resources
from pathlib import Path


def _assets_dir() -> Path:
    override = os.environ.get("SE3GYM_ASSETS")
    if override:
        return Path(override)
    try:
        root = resources.files("se3gym_assets")
    except ModuleNotFoundError:  # a source tree on sys.path without an install: the folder beside it
        return Path(__file__).resolve().parents[1] / "assets"
    return Path(str(root))  # a regular package installs as a folder on disk


#: The shipped assets folder (``SE3GYM_ASSETS`` overrides it).
ASSETS = _assets_dir()


def asset(name: str) -> Path:
    """Path of a shipped asset; raises ``FileNotFoundError`` naming the path if it is missing."""
    p = ASSETS / name
    if not p.exists():
        raise FileNotFoundError(f"asset not found: {p} (is se3gym installed? 'pip install .' ships the assets)")
    return p


def resolve(path: str | Path) -> Path:
    """A path as a config or a command gives it: as is when it exists; otherwise one that starts
    with ``assets/`` names the shipped asset (so ``assets/configs/pretrain.toml`` and a config's
    ``init = "assets/generator.pt"`` work from any folder, with any install)."""
    p = Path(path)
    if p.exists() or not p.parts or p.parts[0] != "assets":
        return p
    shipped = ASSETS.joinpath(*p.parts[1:])
    return shipped if shipped.exists() else p
