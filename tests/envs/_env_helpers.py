"""Shared helpers of the environment and policy tests: a tiny untrained generator and its checkpoint."""
from pathlib import Path

import torch

from se3gym.generator.model import Generator, GeneratorConfig

TINY_NET = dict(width=32, depth=2, metric_dim=16, heads=2, attn_dim=16)


def tiny_generator(seed: int = 0, degree: int = 6) -> Generator:
    """An untrained tiny generator (degree 6: 3 free coefficient vectors, action dim 19)."""
    torch.manual_seed(seed)
    return Generator(GeneratorConfig.make(network=dict(TINY_NET), degree=degree)).eval()


def tiny_checkpoint(folder: Path, seed: int = 0) -> Path:
    """Save :func:`tiny_generator` to ``folder/tiny.pt`` (for subprocesses and vector envs)."""
    path = Path(folder) / "tiny.pt"
    if not path.exists():
        tiny_generator(seed).save(path)
    return path
