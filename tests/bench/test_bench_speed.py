"""`se3gym bench speed` on a tiny setting: one row per batch size, ratios consistent with the timings."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_helpers import is_png, tables, tiny_checkpoint  # noqa: E402

from se3gym.cli import main  # noqa: E402


def test_speed_runner_tables(tmp_path):
    ckpt = tiny_checkpoint(tmp_path)
    out = tmp_path / "out"
    assert main(["bench", "speed", "--checkpoint", str(ckpt), "--batch-sizes", "1,4,16", "--repeats", "1",
                 "--n", "2", "--methods", "opt", "--max-iter", "2", "--threads", "1", "--out", str(out)]) == 0
    res = json.loads((out / "speed.json").read_text())
    assert is_png(out / "speed.png")
    assert [r["batch"] for r in res["rows"]] == [1, 4, 16]
    sv = res["solvers"]["opt"]
    assert len(sv["times_s"]) == 2 and sv["s_per_problem"] == pytest.approx(sum(sv["times_s"]) / 2, rel=1e-12)
    for r in res["rows"]:
        assert r["throughput_per_s"] == pytest.approx(r["batch"] / (r["latency_ms"] / 1e3), rel=1e-12)
        assert r["throughput_refine_per_s"] == pytest.approx(r["batch"] / (r["latency_refine_ms"] / 1e3), rel=1e-12)
        assert r["ratio_opt"] == pytest.approx(sv["s_per_problem"] * r["throughput_per_s"], rel=1e-12)
        assert r["ratio_opt_refine"] == pytest.approx(sv["s_per_problem"] * r["throughput_refine_per_s"], rel=1e-12)
        assert r["latency_ms"] > 0 and r["latency_refine_ms"] > 0
    main_table, solver_table = tables((out / "speed.md").read_text())
    assert [row[0] for row in main_table[1:]] == ["1", "4", "16"] and len(main_table[0]) == 6
    for row, r in zip(main_table[1:], res["rows"]):  # the table shows the JSON's figures
        assert [float(x) for x in row[1:5]] == pytest.approx(
            [r["latency_ms"], r["throughput_per_s"], r["latency_refine_ms"], r["throughput_refine_per_s"]], rel=1e-3)
        assert [float(x) for x in row[5].split(",")] == pytest.approx([r["ratio_opt"], r["ratio_opt_refine"]], rel=1e-3)
    assert solver_table[1][0] == "Reference optimizer"
    assert float(solver_table[1][1]) == pytest.approx(sv["s_per_problem"], rel=1e-3)
    assert res["machine"]["cpu"] and res["machine"]["usable_cpus"] >= 1  # where it was measured


def test_speed_runner_without_solvers_and_bad_sizes(tmp_path):
    ckpt = tiny_checkpoint(tmp_path)
    out = tmp_path / "out"
    assert main(["bench", "speed", "--checkpoint", str(ckpt), "--batch-sizes", "2", "--repeats", "1",
                 "--methods", "none", "--threads", "1", "--out", str(out)]) == 0
    res = json.loads((out / "speed.json").read_text())
    assert res["solvers"] == {} and len(res["rows"]) == 1
    assert len(tables((out / "speed.md").read_text())) == 1
    assert main(["bench", "speed", "--checkpoint", str(ckpt), "--batch-sizes", "0,4", "--out", str(out)]) == 2
    assert main(["bench", "speed", "--checkpoint", str(ckpt), "--batch-sizes", "a", "--out", str(out)]) == 2
