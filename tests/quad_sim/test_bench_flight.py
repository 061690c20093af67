"""``se3gym bench flight`` on a tiny setting: table, JSON and Markdown land in the output folder."""
import argparse
import json

from se3gym.bench import flight


def test_flight_runner_tiny(tmp_path, capsys):
    p = argparse.ArgumentParser()
    flight.build_parser(p)
    args = p.parse_args(["--out", str(tmp_path), "--duration", "0.2", "--repeats", "1"])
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
