import csv
import dataclasses

import pytest
import torch

from se3gym.generator import Generator
from se3gym.generator.train import RunConfig, TrainConfig, draw, lr_at, split, stage_at, train
from se3gym.paths import ASSETS


def _tiny(tmp_path, **train_kw):
    run = RunConfig.from_toml(ASSETS / "configs" / "tiny.toml")
    return dataclasses.replace(run, train=dataclasses.replace(run.train, out_dir=str(tmp_path), **train_kw))


def _params(model):
    return torch.cat([p.detach().flatten() for p in model.parameters()])


def test_interrupted_run_resumes_to_the_same_weights(tmp_path):
    """Stopped after 3 steps and resumed, a run ends bit-for-bit where an uninterrupted one does:
    data are seeded per step, the snapshot carries optimizer state and multipliers."""
    _, straight = train(_tiny(tmp_path / "a"), resume=False, log=lambda m: None)
    train(_tiny(tmp_path / "b", stop_after=3), resume=False, log=lambda m: None)
    snap = torch.load(tmp_path / "b" / "last.pt", weights_only=True)
    assert snap["step"] == 3 and "optimizer" in snap and "multipliers" in snap
    lines = []
    _, resumed = train(_tiny(tmp_path / "b"), resume=True, log=lines.append)
    assert any("resumed" in line and "step 3" in line for line in lines)
    torch.testing.assert_close(_params(resumed), _params(straight), rtol=0, atol=0)


def test_checkpoint_and_log_contents(tmp_path):
    export = tmp_path / "gen.pt"
    metrics, _ = train(_tiny(tmp_path, export=str(export)), resume=False, log=lambda m: None)
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert [int(r["step"]) for r in rows] == [3, 6]
    for key in ("train_loss", "val_pose", "val_dyn", "val_objective", "lambda_pose", "stage"):
        assert key in rows[0]
    model = Generator.load(export)
    assert model.meta["data"]["version"] >= 1 and model.meta["data"]["fingerprint"]
    assert model.meta["metrics"]["step"] == 6 and model.meta["run"]["train"]["steps"] == 6
    assert metrics["val_finite"] == 1.0


def test_curriculum_and_schedule():
    tc = TrainConfig(steps=100, curriculum=[[1, 1, 0.2], [3, 2, 0.3], [5, 3, 0.5]], warmup=10)
    assert [stage_at(tc, s) for s in (0, 19, 20, 49, 50, 99, 150)] == [(1, 1), (1, 1), (3, 2), (3, 2), (5, 3), (5, 3), (5, 3)]
    assert lr_at(tc, 0) == pytest.approx(tc.lr / 10) and lr_at(tc, 9) == pytest.approx(tc.lr)
    assert lr_at(tc, 100) == pytest.approx(tc.lr_min)
    with pytest.raises(ValueError, match="sum to 1"):
        TrainConfig(curriculum=[[1, 1, 0.5]])
    with pytest.raises(ValueError, match="families"):
        TrainConfig(curriculum=[[6, 1, 1.0]])


def test_family_weights_split_the_batch():
    """``family_weights``: the batch split in proportion over the unlocked cells (largest remainders),
    the even split unchanged without them; validation of the weights."""
    assert split(10, [1, 1, 1]) == [4, 3, 3] and split(512, [1.0] * 15) == [35] * 2 + [34] * 13
    assert split(10, [1, 3, 1]) == [2, 6, 2] and split(7, [0, 1]) == [0, 7] and sum(split(513, [1, 2, 3])) == 513
    from se3gym.generator.data import DataConfig, FAMILIES, PHASES

    cells = [(f, p) for f in FAMILIES for p in PHASES[:1]]
    ps = draw(cells, 60, DataConfig(), 0, torch.float64, {"WB": 3.0, "W0": 0.0})
    counts = torch.bincount(ps.family, minlength=len(FAMILIES)).tolist()
    assert counts == [0, 10, 30, 10, 10]  # W0 none, WB three shares
    even = draw(cells, 60, DataConfig(), 0, torch.float64)
    assert torch.bincount(even.family).tolist() == [12] * 5
    torch.testing.assert_close(draw(cells, 60, DataConfig(), 0, torch.float64, {}).W, even.W, rtol=0, atol=0)
    assert TrainConfig(family_weights={"WCB": 2, "WB": 3}).family_weights == {"WB": 3.0, "WCB": 2.0}
    with pytest.raises(ValueError, match="unknown family 'WX'"):
        TrainConfig(family_weights={"WX": 1.0})
    with pytest.raises(ValueError, match=r"family_weights\['WB'\]"):
        TrainConfig(family_weights={"WB": -1.0})
    with pytest.raises(ValueError, match="no share of the batch"):
        TrainConfig(family_weights={"W0": 0.0}, curriculum=[[1, 1, 0.5], [5, 3, 0.5]])


def test_config_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nsteps = 'many'\n")
    with pytest.raises(ValueError):
        RunConfig.from_toml(bad)
    bad.write_text("[trainer]\n")
    with pytest.raises(ValueError, match="unknown config sections"):
        RunConfig.from_toml(bad)
    with pytest.raises(FileNotFoundError):
        RunConfig.from_toml(tmp_path / "missing.toml")


def test_pretrain_config_is_the_paper_architecture():
    run = RunConfig.from_toml(ASSETS / "configs" / "pretrain.toml")
    net = run.generator.network
    assert (net.width, net.depth, run.train.batch, run.generator.degree) == (384, 4, 512, 12)
    assert 50 <= run.loss.el_points <= 100
    assert run.train.curriculum[0][:2] == (1, 1) and run.train.curriculum[-1][:2] == (5, 3)
    # the shipped model's chain: the continued runs train the same model on the same loss, each from
    # the export before it (never from assets/generator.pt, which is the chain's last export)
    chain = ["continue", "continue_weighted", "continue_weighted_2", "continue_weighted_3", "continue_weighted_4"]
    runs = {"pretrain": run} | {n: RunConfig.from_toml(ASSETS / "configs" / f"{n}.toml") for n in chain}
    for name, r in runs.items():
        assert r.generator == run.generator and r.loss == run.loss, name
    names = ["pretrain"] + chain
    for a, b in zip(names, names[1:]):
        assert runs[b].train.init == runs[a].train.export, (a, b)
    assert all(not r.train.export.startswith("assets/") for r in runs.values())
    assert runs["continue_weighted_3"].train.family_weights == {"WB": 4.0, "WCB": 4.0}
    # the control of pass 1: the same run without the weights (the even split), into its own folder
    control = RunConfig.from_toml(ASSETS / "configs" / "continue_unweighted.toml")
    w1 = runs["continue_weighted"]
    assert control.generator == w1.generator and control.loss == w1.loss
    assert control.train.family_weights in (None, {}) and w1.train.family_weights == {"WB": 3.0, "WCB": 3.0}
    assert control.train.init == w1.train.init == runs["continue"].train.export
    assert dataclasses.replace(control.train, family_weights=w1.train.family_weights, out_dir=w1.train.out_dir,
                               export=w1.train.export) == w1.train


def test_training_can_start_from_a_checkpoint(tmp_path):
    """train.init continues a pretrained model: its weights and input statistics are the start (at
    lr = 0 the export equals it), its final multipliers seed the augmented Lagrangian, and a
    checkpoint of another architecture is refused by name."""
    first = tmp_path / "first.pt"
    train(_tiny(tmp_path / "a", export=str(first)), resume=False, log=lambda m: None)
    start = Generator.load(first)
    cont = tmp_path / "cont.pt"
    metrics, _ = train(_tiny(tmp_path / "b", init=str(first), export=str(cont), lr=0.0, lr_min=0.0, steps=2),
                       resume=False, log=lambda m: None)
    torch.testing.assert_close(_params(Generator.load(cont)), _params(start), rtol=0, atol=0)
    torch.testing.assert_close(Generator.load(cont).net.input_scale, start.net.input_scale, rtol=0, atol=0)
    lam0 = start.meta["metrics"]["lambda_pose"]
    assert metrics["lambda_pose"] >= lam0 > RunConfig.from_toml(ASSETS / "configs" / "tiny.toml").loss.lambda0["pose"]
    other = _tiny(tmp_path / "c", init=str(first))
    net = dataclasses.replace(other.generator.network, width=other.generator.network.width + 8)
    other = dataclasses.replace(other, generator=dataclasses.replace(other.generator, network=net))
    with pytest.raises(ValueError, match="width"):
        train(other, resume=False, log=lambda m: None)


@pytest.mark.parametrize("bad, match", [({"lr": -1e-3}, "lr must be a number >= 0"),
                                        ({"grad_clip": 0.0}, "grad_clip must be a number > 0"),
                                        ({"warmup": -1}, "warmup must be an int >= 0"),
                                        ({"steps": True}, "steps must be an int >= 1"),
                                        ({"max_minutes": float("nan")}, "max_minutes must be a number > 0"),
                                        ({"dtype": "float16"}, "dtype must be")])
def test_loop_configs_share_one_validation(bad, match):
    """Pretraining and fine-tuning take their schedule fields from one LoopConfig: the same checks
    and messages for both, each keeping its own defaults."""
    from finetune.stage1 import FinetuneConfig

    for cls in (TrainConfig, FinetuneConfig):
        with pytest.raises(ValueError, match=match):
            cls(**bad)
    assert (TrainConfig().lr, FinetuneConfig().lr) == (1.0e-3, 1.0e-4)
    assert (TrainConfig().steps, FinetuneConfig().steps) == (2000, 400)


def test_resume_refuses_a_snapshot_of_other_settings(tmp_path):
    """out_dir's snapshot came from a run with another loss: resuming it under the new settings
    would train neither, so it is refused, naming the key."""
    train(_tiny(tmp_path, stop_after=3), resume=False, log=lambda m: None)
    run = _tiny(tmp_path)
    other = dataclasses.replace(run, loss=dataclasses.replace(run.loss, w_energy=0.5))
    with pytest.raises(ValueError, match=r"run\.loss\.w_energy: 1\.0 != 0\.5"):
        train(other, resume=True, log=lambda m: None)
    lines = []
    train(run, resume=True, log=lines.append)  # the same settings (but stop_after) resume
    assert any("resumed" in line and "step 3" in line for line in lines)
