"""Output helpers of the benchmark runners (the shared ones live in :mod:`se3gym.results`)."""
from __future__ import annotations

from pathlib import Path

from se3gym.results import machine_info, markdown_table, write_results  # noqa: F401  (the runners' imports)

#: Default output folder of every benchmark: never the committed ``docs/results/`` (regenerate
#: those with ``--out docs/results --force``).
RESULTS_DIR = Path("runs/bench")
