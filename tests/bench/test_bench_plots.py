"""The shared benchmark plots: binning rules and PNG output (zeros, NaN and empty cells included)."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_helpers import is_png  # noqa: E402

from se3gym.bench import plots  # noqa: E402


def test_bins_switch_to_log_over_two_decades():
    edges, log = plots._bins([np.array([1e-6, 1e-2, 0.0]), np.array([1.0])], n=10)
    assert log and len(edges) == 11
    np.testing.assert_allclose(edges[0], 1e-6)  # the zero is not a log edge
    np.testing.assert_allclose(edges[-1], 1.0, rtol=1e-8)
    np.testing.assert_allclose(np.diff(np.log(edges)), np.full(10, np.log(1e6) / 10), rtol=1e-6)
    edges, log = plots._bins([np.array([1.0, 5.0, 50.0])], n=7)
    assert not log and edges[0] == 1.0 and edges[-1] == 50.0 and len(edges) == 8
    edges, log = plots._bins([np.array([2.0, 2.0])], n=4)
    assert not log and edges[0] == 1.5 and edges[-1] == 2.5
    edges, log = plots._bins([np.array([np.nan])], n=4)
    assert not log and len(edges) == 5


def test_plots_write_pngs(tmp_path):
    rng = np.random.default_rng(0)
    samples = {"A": {"pose": rng.random(20) * 1e-3, "energy": rng.random(20) * 1e3, "T": 1 + rng.random(20),
                     "dyn": np.r_[np.zeros(10), rng.random(10)]},
               "B": {"pose": np.r_[np.nan, 1e-12 * np.ones(19)], "energy": rng.random(20), "T": np.ones(20)}}
    assert is_png(plots.histograms(samples, tmp_path / "h.png", title="t"))
    paths = {("W0", "RR"): rng.random((2, 9, 3)), ("WH", "MM"): rng.random((1, 9, 3))}
    assert is_png(plots.trajectory_grid(paths, ["W0", "WH"], ["RR", "RM", "MM"], tmp_path / "sub" / "g.png"))
    assert is_png(plots.speed_plot([1, 4, 16], {"plan": [1e-3, 2e-3, 5e-3]}, {"opt": 2.0}, tmp_path / "s.png"))


def test_histograms_survive_extreme_values(tmp_path):
    """Diverged baselines give values near the float limits (a 77-minute benchmark run once died
    here in matplotlib's log-axis tick code, before writing its results)."""
    extreme = {"X": {"pose": np.array([1e-320, 1e-30, 1.0, 1e308, np.inf]),
                     "energy": np.array([0.0, 3.5, 40.0, 2.5e261, 1e300, 1e305, 2.0]),
                     "T": np.array([1.0, 2.0]), "dyn": np.array([0.0, 5e-324, 1e250])}}
    assert is_png(plots.histograms(extreme, tmp_path / "x.png"))
    # the case that broke: a baseline's energies up to 1e261 beside sane ones (its mean far off the axis)
    diverged = {"ours": {"energy": np.array([2.3, 100.0, 5000.0])}, "bvp": {"energy": np.array([3.5, 2.5e261])}}
    assert is_png(plots.histograms(diverged, tmp_path / "d.png", figures=[("energy", "J")]))
    edges, log = plots._bins([np.array([1e-320, 1e-5, 1.0, 1e308])])
    assert log and np.all(np.isfinite(edges)) and edges[0] >= 1e-300 * 0.99
