"""Result files every command shares: Markdown tables, the machine a figure was measured on,
JSON + Markdown written atomically. (Benchmarks, fine-tuning and policy evaluations all use them.)"""
from __future__ import annotations

import json
import os
import platform
import time
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

from se3gym._io import atomic_write_text

__all__ = ["cpu_model", "machine_info", "markdown_table", "usable_cpus", "write_results"]


@lru_cache(maxsize=1)
def cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo`` on Linux, ``platform`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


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
    """Where a figure was measured: CPU model, core counts, torch and its threads, date (figures
    from different machines are not to be compared as if equal)."""
    import torch

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu": cpu_model(),
        "arch": platform.machine(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": usable_cpus(),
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
