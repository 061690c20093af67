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
