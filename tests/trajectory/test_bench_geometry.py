"""`se3gym bench geometry` on a tiny setting: table and JSON are complete."""
import json

from se3gym.cli import main


def test_bench_geometry_tiny(tmp_path, capsys):
    rc = main(["bench", "geometry", "--batch", "3", "--steps", "4", "--points", "5", "--degree", "6",
               "--repeats", "2", "--dtype", "float64", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    data = json.loads((tmp_path / "geometry.json").read_text())
    md = (tmp_path / "geometry.md").read_text()
    names = [r["name"] for r in data["results"]]
    for want in ("so3.exp", "so3.log", "se3.exp", "se3.log", "end pose, magnus4, 4 steps", "end pose, euler, 4 steps",
                 "energy J_3 (exact quadrature)", "EL residual E_3, 5 points", "end pose + E_3 (4 steps, 5 points)"):
        assert want in names, want
        assert want in md and want in out
    assert names.count("se3.exp") == 2  # on batch and on batch x steps elements
    for r in data["results"]:
        assert r["median_ms"] > 0 and r["min_ms"] > 0 and r["min_ms"] <= r["median_ms"] and r["cpu_median_ms"] >= 0
    assert data["torch_threads"] >= 1 and data["machine"]["torch"] and len(data["load_average_1min"]) == 2
    assert data["config"]["batch"] == 3 and data["config"]["dtype"] == "float64"
    assert md.count("\n|") == len(names) + 2  # header + separator + one line per row


def test_bench_geometry_rejects_bad_options(tmp_path, capsys):
    assert main(["bench", "geometry", "--batch", "0", "--out", str(tmp_path)]) == 2
    assert "--batch" in capsys.readouterr().err
