import pytest
import torch

from se3gym.generator import Generator
from se3gym.generator import checkpoint as ckpt

from _gen_helpers import problems, tiny_model


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    model = tiny_model(perturb=0.02)
    path = tmp_path_factory.mktemp("ckpt") / "gen.pt"
    model.save(path, {"metrics": {"val_pose": 0.1}, "note": "test"})
    return model, path


def test_round_trip_gives_the_same_plans(saved):
    model, path = saved
    loaded = Generator.load(path)
    assert loaded.cfg == model.cfg and loaded.meta["note"] == "test"
    ps = problems("WB", "RM", 5)
    a = model.plan(ps.boundary(), ps.W)
    b = loaded.plan(ps.boundary(), ps.W)
    torch.testing.assert_close(a.normalized, b.normalized, rtol=0, atol=0)
    torch.testing.assert_close(a.T, b.T, rtol=0, atol=0)
    obj = torch.load(path, weights_only=True)  # plain data: loads without unpickling code
    assert all(v.dtype == torch.float32 for v in obj["state_dict"].values() if v.is_floating_point())


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        Generator.load(tmp_path / "nope.pt")


def test_corrupt_file(saved, tmp_path):
    _, path = saved
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="corrupt"):
        Generator.load(bad)


def _rewrite(saved, tmp_path, edit):
    _, path = saved
    obj = torch.load(path, weights_only=True)
    edit(obj)
    out = tmp_path / "edited.pt"
    torch.save(obj, out)
    return out


@pytest.mark.parametrize("edit, msg", [
    (lambda o: o.update(format="something-else"), "not a generator checkpoint"),
    (lambda o: o.update(version=99), "version 99"),
    (lambda o: o["state_dict"].pop("net.head_c.weight"), r"missing keys \['net.head_c.weight'\]"),
    (lambda o: o["state_dict"].update(extra=torch.zeros(1)), r"unexpected keys \['extra'\]"),
    (lambda o: o["state_dict"].update({"net.head_tau.bias": torch.zeros(3)}), "wrong shapes: net.head_tau.bias"),
    (lambda o: o["generator"].update(variant="mixed"), "config this code cannot build"),
    (lambda o: o.pop("state_dict"), "lacks 'state_dict'"),
])
def test_mismatched_checkpoints_name_the_problem(saved, tmp_path, edit, msg):
    with pytest.raises(ValueError, match=msg):
        Generator.load(_rewrite(saved, tmp_path, edit))


def test_atomic_save_leaves_no_temporary(tmp_path):
    ckpt.atomic_save({"a": torch.zeros(2)}, tmp_path / "x.pt")
    assert [p.name for p in tmp_path.iterdir()] == ["x.pt"]


def test_pretrained_loads_the_shipped_model():
    from se3gym.generator.pretrained import pretrained_path

    try:
        pretrained_path()
    except FileNotFoundError:
        pytest.skip("assets/generator.pt not trained yet")
    model = Generator.pretrained()
    assert model.meta["data"]["version"] >= 1 and "metrics" in model.meta
    ps = problems("WCB", "MM", 8, dtype=torch.float32)
    poly = model.plan(ps.boundary(), ps.W)
    assert bool(torch.isfinite(poly.normalized).all()) and bool((poly.T <= 10.0).all())
