import argparse
import json

import pytest
import torch

from se3gym import primitives_cli
from se3gym.generator import Generator


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("ckpt") / "g.pt"
    Generator().save(p)
    return p


def test_library_only_varies_terminal_conditions():
    prob, goal, fams, phases = primitives_cli.sample_library(4, seed=1, perturb=0.1)
    assert prob["g"].shape == (5, 3, 4, 4, 4) and prob["W"].shape == (5, 3, 4, 6, 6)
    # per cell: one start state and one metric, several goals around the shared nominal goal
    assert bool((prob["xi0"] == prob["xi0"][:, :, :1]).all())
    assert bool((prob["W"] == prob["W"][:, :, :1]).all())
    assert float((prob["g"] - goal).abs().amax()) > 1e-3
    assert bool((prob["xi0"][:, 0] == 0).all())  # RR starts at rest
    with pytest.raises(ValueError, match="n must be"):
        primitives_cli.sample_library(0, seed=1, perturb=0.1)


def test_primitives_runner_writes_grid_rrd_and_json(tmp_path, ckpt, capsys):
    p = argparse.ArgumentParser()
    primitives_cli.build_parser(p)
    args = p.parse_args(["--checkpoint", str(ckpt), "--n", "3", "--out", str(tmp_path)])
    assert primitives_cli.run(args) == 0
    out = capsys.readouterr().out
    assert out.count("\n| W") == 15  # one table row per family x phase
    res = json.loads((tmp_path / "primitives.json").read_text())
    assert len(res["cells"]) == 15
    for c in res["cells"]:
        assert 0 <= c["selected"] < 3 and c["selected_error"] <= c["median_error"]
    assert (tmp_path / "primitives.png").stat().st_size > 20_000
    from rerun.chunk import RrdReader

    entities = {c.entity_path for c in RrdReader(str(tmp_path / "primitives.rrd")).stream().to_chunks()}
    assert sum(e.startswith("/primitives/") for e in entities) == 30


def test_primitives_at_an_agility_setting_are_the_same_library_in_si(tmp_path, ckpt, capsys):
    """--agility/--length-unit/--regime report the planning-unit library in SI: durations / agility,
    the same selection (the problems are the same), the envelope of the generator's limits there."""
    p = argparse.ArgumentParser()
    primitives_cli.build_parser(p)
    base = ["--checkpoint", str(ckpt), "--n", "3", "--no-rrd"]
    assert primitives_cli.run(p.parse_args(base + ["--out", str(tmp_path / "pu")])) == 0
    assert primitives_cli.run(p.parse_args(base + ["--out", str(tmp_path / "si"), "--agility", "4",
                                                   "--length-unit", "0.5"])) == 0
    assert "library in SI at agility 4 on the 0.5 m length unit" in capsys.readouterr().out
    pu, si = (json.loads((tmp_path / d / "primitives.json").read_text()) for d in ("pu", "si"))
    assert pu["units"] is None and si["units"]["agility"] == 4.0 and si["units"]["length_unit"] == 0.5
    env = si["units"]["envelope"]
    from se3gym.envs.units import PlanningUnits

    gentle = PlanningUnits(length=0.5).envelope(Generator.load(ckpt).cfg.limits)
    assert env["speed"] == pytest.approx(4 * gentle["speed"]) and env["body_rate"] == pytest.approx(4 * gentle["body_rate"])
    assert env["acceleration"] == pytest.approx(16 * gentle["acceleration"])
    for a, b in zip(pu["cells"], si["cells"]):
        assert a["selected"] == b["selected"] and b["selected_T"] == pytest.approx(a["selected_T"] / 4)
    assert "Positions and durations in SI at agility 4" in (tmp_path / "si" / "primitives.md").read_text()
    # a regime's pair; --agility overrides its agility; a length unit alone is refused
    assert primitives_cli.library_units(None, None, "sprint").length == 0.5
    assert primitives_cli.library_units(2.0, None, "sprint").agility == 2.0
    assert primitives_cli.library_units(None, None, None) is None
    with pytest.raises(ValueError, match="--length-unit needs --agility"):
        primitives_cli.library_units(None, 0.5, None)
    with pytest.raises(ValueError, match="agility must be"):
        primitives_cli.library_units(-1.0, None, None)
