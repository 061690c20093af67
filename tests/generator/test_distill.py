"""Distillation targets: the loss, the targets file (resume, refusals) and training with it."""
import dataclasses

import pytest
import torch

from se3gym.generator import distill
from se3gym.generator.data import ProblemSet
from se3gym.generator.train import RunConfig, train
from se3gym.paths import ASSETS

from _gen_helpers import problems, tiny_model


def _problem_set(n=6):
    return ProblemSet.cat([problems("WB", "RM", n // 2, seed=3), problems("W0", "MM", n - n // 2, seed=4)])


def test_distill_loss_is_zero_at_the_target_and_weights_the_metric():
    torch.manual_seed(0)
    W = torch.diag(torch.tensor([1.0, 1.0, 1.0, 100.0, 1.0, 1.0], dtype=torch.float64)).expand(2, 6, 6)
    c_star = torch.randn(2, 6, 5, dtype=torch.float64)  # (normalised coefficients here)
    tau = torch.tensor([0.3, -0.2], dtype=torch.float64)
    assert float(distill.distill_loss(c_star, tau, c_star, tau, W).abs().max()) == 0.0
    dc = torch.zeros_like(c_star)
    heavy, light = dc.clone(), dc.clone()
    heavy[:, 3, 0], light[:, 0, 0] = 0.1, 0.1  # the same coefficient error along a heavy / light axis
    l_heavy = distill.distill_loss(c_star + heavy, tau, c_star, tau, W)
    l_light = distill.distill_loss(c_star + light, tau, c_star, tau, W)
    assert bool((l_heavy > 50 * l_light).all())
    # relative: scaling the plan scales nothing; the duration error adds its square
    torch.testing.assert_close(distill.distill_loss(3 * (c_star + heavy), tau, 3 * c_star, tau, W), l_heavy)
    torch.testing.assert_close(distill.distill_loss(c_star, tau + 0.5, c_star, tau, W), torch.full((2,), 0.25, dtype=torch.float64))


def test_targets_are_the_optimal_refinement_and_resume(tmp_path):
    gen = tiny_model(perturb=0.05)
    ps = _problem_set()
    out = tmp_path / "t.pt"
    meta = {"generator_sha256": "x", "split": "train"}
    full = distill.make_targets(gen, ps, out, batch=4, meta=meta, progress=False)
    assert full["done"] == full["n"] == len(ps)
    for sl in (slice(0, 4), slice(4, 6)):  # the same batches (the polish's stopping is per batch)
        sub = ps[sl]
        prop = gen.propose(sub.boundary().to(torch.float32), sub.W.float(), refine="optimal", warn=False)
        torch.testing.assert_close(full["c"][sl], prop.c, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(full["tau"][sl], prop.tau, rtol=1e-5, atol=1e-5)
        assert bool((full["pose_error"][sl] <= 1e-10).all())
    # an interrupted run (first batch written) resumes to the same file
    part = tmp_path / "part.pt"
    distill._write(part, ps, full["c"][:4], full["tau"][:4], full["pose_error"][:4], 4, meta)
    with pytest.raises(ValueError, match="unfinished"):
        distill.TargetSet(part)
    again = distill.make_targets(gen, ps, part, batch=4, meta=meta, progress=False)
    torch.testing.assert_close(again["c"], full["c"])
    with pytest.raises(ValueError, match="another run"):
        distill.make_targets(gen, ps, part, batch=4, meta={**meta, "split": "val"}, progress=False)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable targets file"):
        distill.TargetSet(bad)
    with pytest.raises(FileNotFoundError):
        distill.TargetSet(tmp_path / "missing.pt")


def test_training_with_targets_lowers_the_distillation_loss(tmp_path):
    """With only the distillation term (all other weights off) a few steps move the network
    towards the targets; the term is logged and the targets' origin is in the checkpoint."""
    gen = tiny_model(perturb=0.05)
    ps = _problem_set(8)
    targets = tmp_path / "t.pt"
    distill.make_targets(gen, ps, targets, batch=8, meta={"generator_sha256": "x"}, progress=False)
    init = tmp_path / "init.pt"
    gen.save(init)
    run = RunConfig.from_toml(ASSETS / "configs" / "tiny.toml")
    run = dataclasses.replace(run, generator=gen.cfg,
                              train=dataclasses.replace(run.train, out_dir=str(tmp_path / "run"), steps=1,
                                                        init=str(init), distill=str(targets), distill_batch=8,
                                                        distill_weight=1.0, lr=0.0, warmup=1))
    metrics0, _ = train(run, resume=False, log=lambda m: None)
    run = dataclasses.replace(run, train=dataclasses.replace(run.train, out_dir=str(tmp_path / "run2"), steps=40,
                                                             lr=3e-3, lr_min=3e-3, eval_every=40, batch=4))
    run = dataclasses.replace(run, loss=dataclasses.replace(run.loss, w_energy=0.0, w_el=0.0, alpha_t=0.0,
                                                            use_pose=False, use_dyn=False))
    metrics, trained = train(run, resume=False, log=lambda m: None)
    assert metrics["train_distill"] < 0.5 * metrics0["train_distill"], (metrics0["train_distill"], metrics["train_distill"])
    with pytest.raises(ValueError, match="distill_weight"):
        dataclasses.replace(run.train, distill_weight=-1.0)
