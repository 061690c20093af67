"""Dataset files: layout, determinism across worker counts, atomic writes, resume, bad files."""
import json
import os
from pathlib import Path

import pytest
import torch

from se3gym.cli import main
from se3gym.generator import data_io
from se3gym.generator.data_io import load_dataset, read_meta, write_dataset

FAM, PH = ["W0", "WC"], ["RR", "MM"]


def _files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    write_dataset(out, 10, seed=3, families=FAM, phases=PH, workers=1, progress=False)
    return out


def test_layout_and_load(reference):
    names = sorted(p.name for p in reference.iterdir())
    assert names == sorted(["meta.json"] + [f"{f}_{p}_{s}.pt" for f in FAM for p in PH for s in ("train", "val", "test")])
    meta = read_meta(reference)
    assert meta["seed"] == 3 and meta["version"] == data_io.VERSION and meta["counts"] == {"train": 8, "val": 1, "test": 1}
    obj = torch.load(reference / "WC_MM_train.pt", weights_only=True)
    assert obj["header"]["family"] == "WC" and obj["header"]["count"] == 8
    assert set(obj["tensors"]) >= {"g", "xi0", "xiT", "dxi0", "dxiT", "W", "family", "phase", "T_hint"}
    train = load_dataset(reference, "train")
    assert len(train) == 8 * 4
    assert train.family_names == ["W0"] * 16 + ["WC"] * 16
    assert train.phase_names[:16] == ["RR"] * 8 + ["MM"] * 8
    only = load_dataset(reference, "test", families=["WC"], phases=["MM"])
    assert len(only) == 1 and only.family_names == ["WC"]
    # shard content is the sampler's draw from the shard seed
    from se3gym.generator.data import sample_problems

    seed = data_io.shard_seed(3, "WC", "MM", "train")
    direct = sample_problems("WC", "MM", 8, generator=torch.Generator().manual_seed(seed))
    assert torch.equal(direct.g, obj["tensors"]["g"])


def test_same_files_for_any_worker_count(reference, tmp_path):
    write_dataset(tmp_path, 10, seed=3, families=FAM, phases=PH, workers=2, progress=False)
    assert _files(tmp_path) == _files(reference)
    other = tmp_path / "other"
    write_dataset(other, 10, seed=4, families=FAM, phases=PH, workers=1, progress=False)
    assert _files(other)["W0_RR_train.pt"] != _files(reference)["W0_RR_train.pt"]


def test_resume_after_interruption(reference, tmp_path):
    out = tmp_path / "run"
    write_dataset(out, 10, seed=3, families=FAM, phases=PH, workers=1, progress=False)
    # an interruption: meta.json not yet written, one shard missing, one left as a temp file,
    # one finished shard kept (its mtime shows whether the rerun skips it)
    (out / "meta.json").unlink()
    (out / "WC_MM_test.pt").unlink()
    os.replace(out / "W0_MM_val.pt", out / ".W0_MM_val.pt.abc123.tmp")
    kept = out / "W0_RR_train.pt"
    os.utime(kept, (1, 1))
    write_dataset(out, 10, seed=3, families=FAM, phases=PH, workers=1, progress=False)
    assert _files(out) == _files(reference)
    assert kept.stat().st_mtime == 1  # skipped, not rewritten
    assert not list(out.glob(".*.tmp"))


def test_changed_request_rewrites_mismatching_shards(reference, tmp_path):
    out = tmp_path / "run"
    write_dataset(out, 10, seed=9, families=FAM, phases=PH, workers=1, progress=False)
    write_dataset(out, 10, seed=3, families=FAM, phases=PH, workers=1, progress=False)
    assert _files(out) == _files(reference)


def test_bad_files_give_clear_errors(reference, tmp_path):
    out = tmp_path / "copy"
    out.mkdir()
    for name, blob in _files(reference).items():
        (out / name).write_bytes(blob)
    meta = json.loads((out / "meta.json").read_text())
    (out / "meta.json").write_text(json.dumps({**meta, "version": 999}))
    with pytest.raises(ValueError, match="version 999"):
        load_dataset(out, "train")
    (out / "meta.json").write_text(json.dumps(meta))
    blob = (out / "W0_RR_val.pt").read_bytes()
    (out / "W0_RR_val.pt").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ValueError, match="sha256"):
        load_dataset(out, "val")
    with pytest.raises(ValueError, match="corrupt"):
        load_dataset(out, "val", verify=False)
    with pytest.raises(FileNotFoundError, match="meta.json"):
        load_dataset(tmp_path, "train")
    with pytest.raises(ValueError, match="split"):
        load_dataset(reference, "dev")
    # a rerun repairs the truncated shard
    write_dataset(out, 10, seed=3, families=FAM, phases=PH, workers=1, progress=False)
    assert _files(out) == _files(reference)


def test_cli(reference, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["data", "--out", str(out), "--n", "10", "--seed", "3", "--workers", "1",
               "--families", *FAM, "--phases", *PH, "--no-progress"])
    assert rc == 0
    assert _files(out) == _files(reference)
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:  # argparse's message and exit status 2
        main(["data", "--out", str(out), "--n", "0", "--no-progress"])
    assert exc.value.code == 2 and "--n: must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["data", "--out", str(out), "--n", "3", "--families", "WX"])
    assert exc.value.code == 2 and "WX" in capsys.readouterr().err


def test_held_out_evaluation_writes_into_a_new_folder(tmp_path):
    """`python -m se3gym.generator.evaluate` on a stored test split: the card's figures as JSON, its
    output folder made first (a missing folder once lost a whole evaluation at the end)."""
    import json

    from se3gym.generator import evaluate

    data = tmp_path / "data"
    assert main(["data", "--out", str(data), "--n", "10", "--seed", "3", "--workers", "1", "--no-progress"]) == 0
    out = tmp_path / "new" / "folder" / "test.json"
    assert evaluate.main(["--data", str(data), "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    s = res["summary"]
    assert res["data"]["seed"] == 3 and s["all"]["n"] == res["n"] == sum(f["n"] for f in s["family"].values()) > 0
    assert s["all"]["pose_refined_max"] < 1e-6 <= s["all"]["pose_raw_max"] and s["all"]["finite"] == 1.0
