"""Where the shipped generator lives: ``assets/generator.pt`` (model card: ``assets/MODEL.md``)."""
from __future__ import annotations

from pathlib import Path

from se3gym.paths import ASSETS

PRETRAINED = "generator.pt"


def pretrained_path() -> Path:
    """Path of the shipped checkpoint; ``FileNotFoundError`` naming it if it is missing."""
    p = ASSETS / PRETRAINED
    if not p.exists():
        raise FileNotFoundError(f"pretrained generator not found: {p} (train it with "
                                f"'se3gym train --config assets/configs/pretrain.toml', see assets/MODEL.md)")
    return p
