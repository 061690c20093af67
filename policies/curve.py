"""The learning curve of an ``se3gym rl train`` run: return, success and crash rate against the
segments trained on, from the run's own records (``monitor/*.monitor.csv``: every training episode;
``eval/evaluations.npz``: the periodic evaluations on held-out seeds), as a PNG."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

__all__ = ["learning_curve", "load_episodes"]


def load_episodes(run: str | Path) -> dict[str, np.ndarray]:
    """Every training episode of a run, in the order they ended: ``segments`` (cumulative steps at
    its end), ``return``, and ``success`` / ``crashed`` where the monitor recorded them (NaN else)."""
    files = sorted(Path(run, "monitor").glob("*.monitor.csv"))
    if not files:
        raise FileNotFoundError(f"no monitor CSV under {Path(run, 'monitor')} (is {run} an 'rl train' folder?)")
    rows = []
    for f in files:
        with f.open() as fh:
            fh.readline()  # the JSON header line
            for r in csv.DictReader(fh):
                rows.append(r)
    rows.sort(key=lambda r: float(r["t"]))
    get = lambda key: np.array([float(r[key]) if r.get(key) not in (None, "") else np.nan for r in rows])  # noqa: E731
    out = {"segments": np.cumsum(get("l")), "return": get("r")}
    for key, name in (("is_success", "success"), ("crashed", "crashed")):  # Monitor writes bools as text
        out[name] = np.array([{"True": 1.0, "False": 0.0, "1.0": 1.0, "0.0": 0.0}.get(r.get(key), np.nan) for r in rows])
    return out


def _rolling(x: np.ndarray, w: int) -> np.ndarray:
    if len(x) == 0:
        return x
    c = np.cumsum(np.insert(np.nan_to_num(x), 0, 0.0))
    n = np.arange(1, len(x) + 1)
    lo = np.maximum(n - w, 0)
    return (c[n] - c[lo]) / (n - lo)


def learning_curve(run: str | Path, out: str | Path, *, window: int = 200, title: str | None = None) -> Path:
    """Plot the run's learning curve to ``out`` (PNG): rolling means over ``window`` training
    episodes, and the evaluation returns where the run has them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = load_episodes(run)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    x = ep["segments"]
    axes[0].plot(x, _rolling(ep["return"], window), label=f"training (mean of {window} episodes)")
    ev = Path(run, "eval", "evaluations.npz")
    if ev.is_file():
        d = np.load(ev)
        axes[0].errorbar(d["timesteps"], d["results"].mean(1), yerr=d["results"].std(1) / np.sqrt(d["results"].shape[1]),
                         fmt="o", ms=3, label="evaluation (held-out seeds)")
    for ax, key, label in ((axes[1], "success", "success rate"), (axes[2], "crashed", "crash rate")):
        if np.isfinite(ep[key]).any():
            ax.plot(x, _rolling(ep[key], window))
        else:
            ax.text(0.5, 0.5, "not recorded by this run", ha="center", va="center", transform=ax.transAxes)
        ax.set_ylabel(label)
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("episode return")
    axes[0].legend(fontsize=7)
    for ax in axes:
        ax.set_xlabel("segments trained on")
        ax.grid(alpha=0.3)
    fig.suptitle(title or f"learning curve: {run}", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
