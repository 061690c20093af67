"""The committed result files belong to the shipped models: the benchmark and the policy evaluation
name the shipped generator's checkpoint, the benchmark's raw rows are what that checkpoint plans,
and the shipped generator beats the previous export where the model card says it does."""
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from se3gym.paths import ASSETS

RESULTS_DIR = Path(__file__).resolve().parents[1] / "docs" / "results"

SHIPPED = hashlib.sha256((ASSETS / "generator.pt").read_bytes()).hexdigest()


def _results(name):
    path = RESULTS_DIR / f"{name}.json"
    if not path.exists():
        pytest.skip(f"{path} is not in this install (a checkout has it)")
    return json.loads(path.read_text())


def test_benchmark_and_policy_evaluation_name_the_shipped_generator():
    assert _results("methods")["checkpoint"]["sha256"] == SHIPPED
    assert _results("rl_eval")["generator_sha256"] == SHIPPED


def test_the_benchmarks_raw_rows_are_the_shipped_generators_plans():
    import torch

    from se3gym.bench.methods import benchmark_problems
    from se3gym.generator import Generator

    res = _results("methods")
    gen = Generator.pretrained()
    for fam in ("WB", "WCB"):
        ps = benchmark_problems(fam, res["settings"]["n"], res["settings"]["seed"])[:3]
        with torch.no_grad():
            poly = gen.plan(ps.boundary(), ps.W, warn=False)
            energy = poly.energy(ps.W, gen.s).numpy()
        stored = res["samples"][fam]["ours"]
        np.testing.assert_allclose(poly.T.numpy(), stored["T"][:3], rtol=1e-5)
        np.testing.assert_allclose(energy, stored["energy"][:3], rtol=1e-3)


def test_the_shipped_generator_beats_the_previous_export_on_the_anisotropic_families():
    res = _results("methods")
    prev = res["previous"]
    assert prev["checkpoint"] != SHIPPED
    for fam in ("WB", "WCB", "WC"):
        now, before = res["objective_ratio"][fam]["ours"], prev["objective_ratio"][fam]["ours"]
        for k in ("median", "p90", "worst"):
            assert now[k] < before[k], (fam, k, now[k], before[k])
    # the cheap mode keeps the quality targets on every family
    for fam in res["families"] + ["all"]:
        fast = res["objective_ratio"][fam]["fast"]
        assert fast["median"] <= 1.1 and fast["worst"] <= 2.0, (fam, fast)
