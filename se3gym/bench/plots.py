"""Plots shared by the benchmark runners (matplotlib, PNG, no global backend state).

- :func:`histograms` — per-sample distributions (pose error, energy, duration, dynamic violation)
  with each mean as a dashed line (red for a single method), one outline per method; zeros on a
  log axis land in the lowest bin (the paper's distribution figure);
- :func:`trajectory_grid` — position paths per metric family (rows) x motion phase (columns)
  (the paper's diverse-trajectory figure);
- :func:`speed_plot` — latency and throughput against batch size, solver times as reference lines.

Figures are built with ``matplotlib.figure.Figure`` and the Agg canvas, so importing this module
never switches the user's pyplot backend.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

HIST_FIGURES = (("pose", "terminal pose error"), ("energy", "energy $J_3$"), ("T", "duration T [s]"),
                ("dyn", "dynamic violation $c_{dyn}$"))


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    from se3gym.outputs import wrote

    wrote(path)
    return path


def _bins(values: list[np.ndarray], n: int = 30) -> tuple[np.ndarray, bool]:
    """Bin edges for pooled values; log-spaced when positive data span more than two decades."""
    allv = np.concatenate([v[np.isfinite(v)] for v in values]) if values else np.zeros(0)
    if allv.size == 0:
        return np.linspace(0.0, 1.0, n + 1), False
    pos = allv[(allv > 1e-300) & (allv < 1e300)]  # log axes need finite, normal logarithms
    if pos.size and pos.max() / pos.min() > 100.0:
        # at most 30 decades either side of the median (diverged baselines reach 1e260, beyond what
        # matplotlib's log ticks survive); values outside land in the end bins
        med = float(np.median(pos))
        lo = max(float(pos.min()), med * 1e-30)
        hi = min(float(pos.max()), med * 1e30, 1e200)
        if hi / lo > 100.0:
            return np.geomspace(lo, hi * (1 + 1e-9), n + 1), True
    lo, hi = float(allv.min()), float(allv.max())
    if hi <= lo:  # all values equal: a unit-wide bin around them
        lo, hi = lo - 0.5, hi + 0.5
    return np.linspace(lo, hi, n + 1), False


def histograms(samples: Mapping[str, Mapping[str, Sequence[float]]], path: Path, title: str = "",
               figures: Sequence[tuple[str, str]] = HIST_FIGURES) -> Path:
    """Per-sample histograms, one panel per figure, one outline per method.

    Args:
        samples: method label -> figure key -> per-sample values (NaN entries are skipped).
        path: PNG to write.
        title: figure title.
        figures: ``(key, axis label)`` per panel; keys missing from a method are skipped.

    Returns:
        ``path``.
    """
    fig = _figure(4.0 * len(figures), 3.4)
    axes = fig.subplots(1, len(figures), squeeze=False)[0]
    colors = [f"C{i}" for i in range(10)]
    for ax, (key, label) in zip(axes, figures):
        data = {m: np.asarray(d[key], dtype=float) for m, d in samples.items() if key in d}
        data = {m: v[np.isfinite(v)] for m, v in data.items()}
        bins, log = _bins(list(data.values()))
        for i, (m, v) in enumerate(data.items()):
            if v.size == 0:
                continue
            shown = np.clip(v, bins[0], bins[-1]) if log else v  # zeros land in the lowest log bin
            ax.hist(shown, bins=bins, histtype="step", lw=1.5, color=colors[i % 10], label=m)
            mean = float(v.mean())
            if bins[0] <= mean <= bins[-1]:  # a mean far outside (diverged samples) would break the axis
                ax.axvline(mean, color="red" if len(data) == 1 else colors[i % 10], ls="--", lw=1.0)
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("samples")
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title + " (dashed: means)")
    return _save(fig, path)


def trajectory_grid(paths: Mapping[tuple[str, str], np.ndarray], families: Sequence[str],
                    phases: Sequence[str], path: Path, title: str = "") -> Path:
    """Position paths per (family, phase) cell in a grid of 3D axes.

    Args:
        paths: ``(family, phase)`` -> (k, N, 3) positions [m] of k trajectories; missing cells stay empty.
        families: row order.
        phases: column order.
        path: PNG to write.
        title: figure title.

    Returns:
        ``path``.
    """
    fig = _figure(3.3 * len(phases), 3.0 * len(families))
    for r, fam in enumerate(families):
        for c, ph in enumerate(phases):
            ax = fig.add_subplot(len(families), len(phases), r * len(phases) + c + 1, projection="3d")
            xyz = paths.get((fam, ph))
            if xyz is not None:
                for i, p in enumerate(np.asarray(xyz, dtype=float)):
                    ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.2, color=f"C{i % 10}")
                    ax.scatter(*p[0], color="k", s=8)
                    ax.scatter(*p[-1], color="red", s=8)
            ax.set_title(f"{fam} / {ph}", fontsize=9)
            ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def orientation_grid(paths: Mapping[str, Mapping[str, np.ndarray]], families: Sequence[str], path: Path,
                     title: str = "") -> Path:
    """The rotation part of plans as curves ``R(t) v`` on the unit sphere, one 3D axis per family.

    Args:
        paths: family -> {"ours": (k, N, 3), "opt": (k, N, 3)} unit vectors; "ours" solid, "opt"
            dashed, the same colour for the same problem.
        families: panel order.
        path: PNG to write.
        title: figure title.

    Returns:
        ``path``.
    """
    fig = _figure(3.3 * len(families), 3.6)
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, np.pi, 13))
    for c, fam in enumerate(families):
        ax = fig.add_subplot(1, len(families), c + 1, projection="3d")
        ax.plot_wireframe(np.cos(u) * np.sin(w), np.sin(u) * np.sin(w), np.cos(w), color="0.85", lw=0.4)
        cell = paths.get(fam, {})
        for style, key in (("-", "ours"), ("--", "opt")):
            for i, p in enumerate(np.asarray(cell.get(key, np.zeros((0, 0, 3))), dtype=float)):
                ax.plot(p[:, 0], p[:, 1], p[:, 2], style, lw=1.4, color=f"C{i % 10}",
                        label=("ours" if key == "ours" else "optimizer") if i == 0 else None)
                ax.scatter(*p[0], color="k", s=8)
                ax.scatter(*p[-1], color="red", s=8)
        ax.set_box_aspect((1, 1, 1))
        ax.set_title(fam, fontsize=9)
        ax.tick_params(labelsize=6)
        if c == 0:
            ax.legend(fontsize=7, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def speed_plot(batch_sizes: Sequence[int], latency_s: Mapping[str, Sequence[float]],
               reference_s: Mapping[str, float], path: Path, title: str = "") -> Path:
    """Latency per call and throughput against batch size (log-log).

    Args:
        batch_sizes: batch sizes B.
        latency_s: series label -> seconds per call at each B.
        reference_s: solver label -> seconds per problem (drawn as horizontal lines: latency at
            B = 1 and throughput ``1 / t``).
        path: PNG to write.
        title: figure title.

    Returns:
        ``path``.
    """
    fig = _figure(10.0, 3.8)
    ax_l, ax_t = fig.subplots(1, 2)
    B = np.asarray(batch_sizes, dtype=float)
    for i, (label, lat) in enumerate(latency_s.items()):
        lat = np.asarray(lat, dtype=float)
        ax_l.plot(B, 1e3 * lat, "o-", color=f"C{i}", label=label)
        ax_t.plot(B, B / lat, "o-", color=f"C{i}", label=label)
    for j, (label, t) in enumerate(reference_s.items()):
        color = f"C{len(latency_s) + j}"
        ax_l.axhline(1e3 * t, ls="--", color=color, label=f"{label} (per problem)")
        ax_t.axhline(1.0 / t, ls="--", color=color, label=label)
    for ax in (ax_l, ax_t):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("batch size")
        ax.grid(True, which="both", alpha=0.3)
    ax_l.set_ylabel("latency per call [ms]")
    ax_t.set_ylabel("throughput [problems/s]")
    ax_l.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return _save(fig, path)
