"""``se3gym bench flight`` on a tiny setting: table, JSON and Markdown land in the output folder."""
import argparse
import json

import pytest

from se3gym.bench import flight


def test_flight_runner_tiny(tmp_path, capsys):
    p = argparse.ArgumentParser()
    flight.build_parser(p)
    args = p.parse_args(["--out", str(tmp_path), "--duration", "0.2", "--repeats", "1", "--physics", "ideal,realistic",
                         "--seeds", "2", "--courses", "0", "--batch", "3"])
    assert flight.run(args) == 0
    data = json.loads((tmp_path / "flight.json").read_text())
    assert set(data["results"]) == {"hover", "step", "figure_eight", "fast_circle", "figure_eight_disturbed"}
    for name, r in data["results"].items():
        assert r["real_time_factor"] > 0 and r["duration_s"] <= 0.2 + 1e-9, name
        assert r["crashed"] is False
    assert data["results"]["hover"]["max_position_error"] < 1e-9
    md = (tmp_path / "flight.md").read_text()
    assert "| fast_circle |" in md and "RTF" in md
    assert "| hover |" in capsys.readouterr().out
    per = data["presets"]
    assert set(per) == {"ideal", "realistic"} and set(per["ideal"]) == {"pd"} and set(per["realistic"]) == {"pd", "preset"}
    for name, ctrls in per.items():
        for ctrl, refs in ctrls.items():
            assert set(refs) == {"figure_eight", "fast_circle"}
            for r in refs.values():
                assert r["flights"] == 2 and r["crash_rate"] == 0 and r["real_time_factor"] > 0
                assert 0 < r["rms_position_error"] <= r["max_position_error"]
    # the realistic world costs tracking: drag, turbulence, noise, latency and parameter errors
    assert per["realistic"]["pd"]["figure_eight"]["rms_position_error"] > 10 * per["ideal"]["pd"]["figure_eight"]["rms_position_error"]
    assert "## Per physics preset" in md and "| realistic | preset | fast_circle |" in md
    lt = data["loops"]
    rows = {(r["loop"], r["vehicles"], r["physics_hz"], r["threads"]): r for r in lt["rows"]}
    assert ("python", 1, 1000, 1) in rows and ("python", 3, 1000, 1) in rows
    if lt["compiled_available"]:
        assert {("compiled", 1, 1000, 1), ("compiled", 1, 500, 1), ("compiled", 3, 1000, 1),
                ("compiled", 3, 1000, lt["cores"]), ("compiled", 3, 500, lt["cores"])} <= set(rows)
    for key, r in rows.items():
        assert r["vehicle_s_per_wall_s"] > 0 and r["ratio_to_python_single"] == pytest.approx(
            r["vehicle_s_per_wall_s"] / rows["python", 1, 1000, 1]["vehicle_s_per_wall_s"])
        if r["physics_hz"] == 1000:  # the same flights as the Python loop's
            assert r["max_position_diff_to_python"] < 1e-9, key
        else:
            assert r["max_position_diff_to_python"] is None and r["rms_position_error_mm"] < 5, key
    assert "## Flight loops" in md and "| compiled |" in md
