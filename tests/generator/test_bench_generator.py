import argparse
import json

import pytest

from se3gym.bench import generator as bench
from se3gym.generator.train import RunConfig, train
from se3gym.paths import ASSETS


def test_bench_runs_on_a_tiny_checkpoint(tmp_path):
    import dataclasses

    run = RunConfig.from_toml(ASSETS / "configs" / "tiny.toml")
    run = dataclasses.replace(run, train=dataclasses.replace(run.train, out_dir=str(tmp_path / "run"), steps=2,
                                                             export=str(tmp_path / "gen.pt")))
    train(run, resume=False, log=lambda m: None)
    p = argparse.ArgumentParser()
    bench.build_parser(p)
    args = p.parse_args(["--checkpoint", str(tmp_path / "gen.pt"), "--batch", "8", "--repeats", "1",
                         "--n-ref", "0", "--threads", "1", "--out", str(tmp_path)])
    assert bench.run(args) == 0
    res = json.loads((tmp_path / "generator.json").read_text())
    import math

    for key in ("batch_plan_integrate_ms", "single_plan_ms", "batch_plan_integrate_torch_ms", "batch_fast_ms",
                "batch_fast_torch_ms", "single_fast_ms", "single_fast_torch_ms"):
        assert math.isfinite(res[key]) and res[key] > 0, key  # a time, measured
    for key in ("batch_refine_extra_ms", "batch_refine_tol1e-6_extra_ms", "batch_energy_refine_extra_ms",
                "single_energy_refine_extra_ms", "single_refine_extra_ms"):
        assert math.isfinite(res[key]), key  # a difference of two times (noise may make it < 0 on tiny work)
    # the figures agree with each other: ratio of the differences, mean <= max, the batch given
    torch_extra, extra6 = res["batch_refine_tol1e-6_extra_torch_ms"], res["batch_refine_tol1e-6_extra_ms"]
    assert res["refine_tol1e-6_speedup_compiled_vs_torch"] == pytest.approx(torch_extra / extra6, rel=1e-9)
    assert res["fast_speedup_compiled_vs_torch_single"] == pytest.approx(
        res["single_fast_torch_ms"] / res["single_fast_ms"], rel=1e-9)
    assert res["batch"] == 8 and isinstance(res["refine_iterations_max"], int)
    assert 1 <= res["refine_iterations_mean"] <= res["refine_iterations_max"] <= 20  # the untrained plans need it
    assert res["raw_pose_error_mean"] > 1e-4  # ... and start far from the goal
    assert res["refined_pose_error_max"] <= 1e-10 and res["energy_refined_pose_error_max"] <= 1e-10
    assert res["energy_energy_refined_mean"] <= res["energy_pose_refined_mean"] and res["energy_ratio_median"] <= 1
    assert isinstance(res["allocator_tuned"], bool)
    assert (tmp_path / "generator.md").read_text().startswith("# Generator speed")


def test_interleaved_timing_calls_in_rounds():
    calls = []
    best = bench._best_interleaved([lambda: calls.append("a"), lambda: calls.append("b")], 3)
    assert calls == ["a", "b"] * 4  # the warm-up round, then 3 rounds
    assert len(best) == 2 and all(0.0 <= t < 1.0 for t in best)
