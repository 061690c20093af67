"""`se3gym bench ablation`: each variant changes exactly its field, trains through the project's
training code for a couple of steps, and lands in a complete table."""
import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_helpers import is_png, tables  # noqa: E402

from se3gym.bench import ablation  # noqa: E402
from se3gym.cli import main  # noqa: E402
from se3gym.generator.model import n_outputs  # noqa: E402
from se3gym.generator.train import RunConfig  # noqa: E402
from se3gym.paths import ASSETS  # noqa: E402

TINY = ASSETS / "configs" / "tiny.toml"


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and k not in ("lambda0", "rho", "eta", "lambda_max"):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@pytest.mark.parametrize("name", list(ablation.VARIANTS))
def test_each_variant_changes_exactly_its_fields(name, tmp_path):
    base = RunConfig.from_toml(TINY)
    full = _flat(ablation.variant_config(base, "full", steps=3, out_dir=tmp_path).to_dict())
    var = ablation.variant_config(base, name, steps=3, out_dir=tmp_path)
    diff = {k for k, v in _flat(var.to_dict()).items() if full[k] != v}
    changed = set(ablation.VARIANTS[name][1])
    if "generator.variant" in changed:  # the head size follows the boundary handling
        changed.add("generator.network.n_out")
    assert diff == changed
    g = var.generator
    assert g.network.n_out == n_outputs(g.variant, g.degree, g.s)
    assert var.train.steps == 3 and var.train.export == "" and var.train.out_dir == str(tmp_path)


def test_unknown_variant_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown variant"):
        ablation.variant_config(RunConfig.from_toml(TINY), "w/o everything", steps=1, out_dir=tmp_path)
    assert main(["bench", "ablation", "--variants", "full,bogus", "--out", str(tmp_path)]) == 2


def test_ablation_runner_trains_and_tabulates(tmp_path):
    out, runs = tmp_path / "out", tmp_path / "runs"
    variants = ["full", "no-dyn", "soft", "lowrank"]
    assert main(["bench", "ablation", "--config", str(TINY), "--steps", "2", "--batch", "16", "--n", "2",
                 "--variants", ",".join(variants), "--runs-dir", str(runs), "--threads", "1",
                 "--out", str(out)]) == 0
    res = json.loads((out / "ablation.json").read_text())
    assert is_png(out / "ablation_hist.png")
    for v in variants:  # trained by se3gym.generator.train for exactly the budget
        snap = torch.load(runs / v / "last.pt", weights_only=True)
        assert snap["step"] == 2 and (runs / v / "log.csv").exists()
        assert res["training"][v]["config"]["train"]["steps"] == 2
        assert all(len(res["samples"][v][k]) == 2 * 5 for k, _ in ablation.FIGS)
    w_full = torch.load(runs / "full" / "last.pt", weights_only=True)["state_dict"]
    w_nodyn = torch.load(runs / "no-dyn" / "last.pt", weights_only=True)["state_dict"]
    assert any(not torch.equal(w_full[k], w_nodyn[k]) for k in w_full)  # the loss change changed training
    assert max(res["samples"]["full"]["bnd"]) < 1e-12 and min(res["samples"]["soft"]["bnd"]) > 1e-8
    loss_t, model_t = tables((out / "ablation.md").read_text())
    assert loss_t[0] == ablation.HEADER and "Energy (median)" in ablation.HEADER
    assert [r[0] for r in loss_t[1:]] == ["Ours (FiLM)", "w/o c_dyn"]
    assert [r[0] for r in model_t[1:]] == ["Ours (FiLM)", "Ours (low-rank)", "Soft (FiLM)"]


def test_a_new_reference_against_stored_variants(tmp_path):
    """--variants-from reuses an earlier run's variant rows (nothing trained) and evaluates only the
    reference checkpoint; other settings than the stored run's are named."""
    out, runs = tmp_path / "out", tmp_path / "runs"
    common = ["--config", str(TINY), "--steps", "2", "--batch", "16", "--n", "2", "--threads", "1",
              "--variants", "full"]
    assert main(["bench", "ablation", *common, "--runs-dir", str(runs), "--out", str(out)]) == 0
    first = json.loads((out / "ablation.json").read_text())
    out2, runs2 = tmp_path / "out2", tmp_path / "runs2"
    assert main(["bench", "ablation", *common, "--runs-dir", str(runs2), "--out", str(out2),
                 "--variants-from", str(out / "ablation.json"), "--checkpoint", "assets/generator.pt"]) == 0
    second = json.loads((out2 / "ablation.json").read_text())
    assert not runs2.exists()  # nothing was trained
    for v in ("full",):
        assert second["samples"][v] == first["samples"][v] and second["training"][v] == first["training"][v]
    assert len(second["samples"]["checkpoint"]["pose"]) == 2 * 5
    assert "Variant rows as stored in" in (out2 / "ablation.md").read_text()
    bad = ["bench", "ablation", *common[:-2], "--variants", "full,no-dyn", "--out", str(tmp_path / "o3"),
           "--variants-from", str(out / "ablation.json")]
    with pytest.raises(ValueError, match=r"no rows for variants \['no-dyn'\]"):
        ablation.run(_args(bad))
    other = ["bench", "ablation", *[("3" if a == "2" and i == 3 else a) for i, a in enumerate(common)],
             "--out", str(tmp_path / "o4"), "--variants-from", str(out / "ablation.json")]
    with pytest.raises(ValueError, match=r"other settings: steps 2 \(here 3\)"):
        ablation.run(_args(other))


def _args(argv):
    import argparse

    p = argparse.ArgumentParser()
    ablation.build_parser(p)
    return p.parse_args(argv[2:])
