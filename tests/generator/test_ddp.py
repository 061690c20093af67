"""Data-parallel training: 2 processes, gloo on the CPU, tiny sizes."""
import dataclasses
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from se3gym.generator.train import RunConfig
from se3gym.paths import ASSETS


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    import torch.distributed as dist

    from se3gym.generator.train import train

    run = RunConfig.from_toml(ASSETS / "configs" / "tiny.toml")
    run = dataclasses.replace(run, loss=dataclasses.replace(run.loss, w_el=0.0), train=dataclasses.replace(
        run.train, out_dir=out, steps=10, eval_every=1, lr=3e-3, warmup=1,
        curriculum=[[1, 3, 1.0]], batch=32))
    metrics, model = train(run, resume=False, log=lambda m: None)
    torch.save({k: v.detach().clone() for k, v in model.state_dict().items()}, f"{out}/rank{rank}.pt")
    torch.save(metrics, f"{out}/metrics{rank}.pt")
    dist.destroy_process_group()


@pytest.mark.slow
def test_two_process_training_keeps_replicas_identical_and_learns(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert set(a) == set(b)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=f"replicas differ in {k}")
    m = torch.load(tmp_path / "metrics0.pt", weights_only=True)
    assert m["ddp_param_max_diff"] == 0.0
    import csv

    rows = list(csv.DictReader(open(tmp_path / "log.csv")))  # rank 0 only
    assert len(rows) == 10
    first = sum(float(r["train_loss"]) for r in rows[:3]) / 3
    last = sum(float(r["train_loss"]) for r in rows[-3:]) / 3
    assert last < first, (first, last)
