"""Shared helpers of the benchmark-runner tests: a tiny untrained generator checkpoint, table parsing."""
from pathlib import Path

import torch

from se3gym.generator.data import FAMILIES, PHASES, sample_problems
from se3gym.generator.model import Generator, GeneratorConfig, features

TINY_NET = dict(width=32, depth=2, metric_dim=16, heads=2, attn_dim=16)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def tiny_checkpoint(folder: Path, seed: int = 0) -> Path:
    """An untrained tiny generator (with input statistics from every cell) saved to ``folder/tiny.pt``."""
    path = Path(folder) / "tiny.pt"
    torch.manual_seed(seed)
    gen = Generator(GeneratorConfig.make(network=dict(TINY_NET)))
    ps = [sample_problems(f, p, 16, generator=torch.Generator().manual_seed(seed + 1)) for f in FAMILIES for p in PHASES]
    gen.set_input_stats(torch.cat([features(q.boundary(), q.W) for q in ps]).float())
    gen.save(path)
    return path


def tables(markdown: str) -> list[list[list[str]]]:
    """Every Markdown table in ``markdown`` as rows of stripped cells (header first, rule dropped).

    Asserts each table is well-formed: every line starts and ends with '|', the rule line has one
    '---' per header cell, and every row has as many cells as the header.
    """
    out, cur = [], []
    for line in markdown.splitlines() + [""]:
        if line.startswith("|"):
            assert line.endswith("|"), line
            cur.append([c.strip() for c in line[1:-1].split("|")])
        elif cur:
            header, rule, *rows = cur
            assert rule == ["---"] * len(header), rule
            assert rows, f"table without rows: {header}"
            for r in rows:
                assert len(r) == len(header) and all(c != "" for c in r), r
            out.append([header] + rows)
            cur = []
    return out


def is_png(path: Path) -> bool:
    return path.exists() and path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG_MAGIC
