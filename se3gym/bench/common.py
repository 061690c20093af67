"""Output helpers of the benchmark runners (the shared ones live in :mod:`se3gym.results`)."""
from __future__ import annotations

from pathlib import Path

from se3gym.results import machine_info, markdown_table, write_results  # noqa: F401  (the runners' imports)

#: Default output folder of every benchmark: never the committed ``docs/results/`` (regenerate
#: those with ``--out docs/results --force``).
RESULTS_DIR = Path("runs/bench")


def earlier_result(path, option: str, what: str, keys, args, need=("settings",)) -> tuple[dict, list[str]]:
    """An earlier runner's result file given by ``option`` (``--previous``, ``--variants-from``), and
    the settings ``keys`` in which it differs from ``args`` (``"k saved (here value)"``, compared as
    text: a stored path is a string). A file that is not JSON or lacks the keys ``need`` raises a
    ``ValueError`` naming ``what`` it should have been."""
    import json

    try:
        stored = json.loads(Path(path).read_text())
        for k in need:
            stored[k]
        saved = stored["settings"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{option} {path}: not {what} ({e})") from None
    differ = [f"{k} {saved.get(k)!r} (here {getattr(args, k)!r})" for k in keys
              if str(saved.get(k)) != str(getattr(args, k))]
    return stored, differ
