"""Where the shipped assets live (MJCF model, checkpoints, configs)."""
from __future__ import annotations

import os
from pathlib import Path

#: The repository's ``assets/`` folder; override with the ``SE3GYM_ASSETS`` environment variable.
ASSETS = Path(os.environ.get("SE3GYM_ASSETS", Path(__file__).resolve().parents[1] / "assets"))


def asset(name: str) -> Path:
    """Path of a shipped asset; raises ``FileNotFoundError`` naming the path if it is missing."""
    p = ASSETS / name
    if not p.exists():
        raise FileNotFoundError(f"asset not found: {p} (install with 'pip install -e .' from a checkout)")
    return p
