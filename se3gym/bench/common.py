"""Shared output helpers for the benchmark runners: Markdown tables, JSON, machine info."""
from __future__ import annotations

from se3gym._io import atomic_write_text

import json
import os
import platform
import time
from pathlib import Path
from typing import Any, Sequence

#: Default output folder of every benchmark: never the committed ``docs/results/`` (regenerate
#: those with ``--out docs/results --force``).
RESULTS_DIR = Path("runs/bench")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Render rows as a GitHub Markdown table; floats get 4 significant digits."""

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def machine_info() -> dict[str, Any]:
    import torch

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def write_results(out_dir: Path, stem: str, payload: dict[str, Any], markdown: str) -> tuple[Path, Path]:
    """Write ``STEM.json`` and ``STEM.md`` under ``out_dir`` atomically; return both paths."""
    out_dir = Path(out_dir)
    j, m = out_dir / f"{stem}.json", out_dir / f"{stem}.md"
    atomic_write_text(j, json.dumps(payload, indent=2, default=float) + "\n")
    atomic_write_text(m, markdown + "\n")
    from se3gym.outputs import wrote

    wrote(j, m)
    return j, m
