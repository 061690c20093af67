"""`se3gym bench methods` on a tiny setting: complete, well-formed tables and consistent figures."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_helpers import is_png, tables, tiny_checkpoint  # noqa: E402

from se3gym.bench import methods  # noqa: E402
from se3gym.cli import main  # noqa: E402
from se3gym.generator.data import PHASES  # noqa: E402
from se3gym.trajectory import T_MAX  # noqa: E402

FAMS = ["W0", "WC"]
METHODS = ["ours", "refine", "fast", "opt", "opt-free"]
N = 3


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("methods")
    ckpt = tiny_checkpoint(tmp)
    out = tmp / "out"
    rc = main(["bench", "methods", "--checkpoint", str(ckpt), "--n", str(N), "--families", ",".join(FAMS),
               "--methods", ",".join(METHODS), "--max-iter", "2", "--opt-max-iter", "2", "--threads", "1", "--traj-per-cell", "1",
               "--out", str(out)])
    assert rc == 0
    return out, json.loads((out / "methods.json").read_text()), (out / "methods.md").read_text()


def test_files_and_tables_are_complete(result):
    out, res, md = result
    for name in ("methods_hist.png", "methods_trajectories.png", "methods_orientation.png"):
        assert is_png(out / name), name
    head, per_family, duration, ratios = tables(md)
    cols = ["Family", "Method", "Success [%]"] + [c for _, c in methods.COLUMNS]
    assert head[0] == cols and per_family[0] == cols
    assert [r[:2] for r in head[1:]] == [["all", methods.METHODS[m]] for m in METHODS]
    assert [r[:2] for r in per_family[1:]] == [[f, methods.METHODS[m]] for f in FAMS for m in METHODS]
    assert [r[0] for r in duration[1:]] == FAMS + ["all"]
    for fam in FAMS + ["all"]:
        assert set(res["summary"][fam]) == set(METHODS)
    assert ratios[0] == ["Family", "Method", "median", "90th percentile", "worst", "above 2x", "within 1.2x"]
    assert [r[:2] for r in ratios[1:]] == [[f, methods.METHODS[m]] for f in FAMS + ["all"] for m in ("ours", "fast")]


def test_the_ratio_table_is_the_per_problem_objective_ratio(result):
    _, res, _ = result
    for fam in FAMS:
        s = res["samples"][fam]
        opt = np.asarray(s["opt-free"]["energy"]) + 50.0 * np.asarray(s["opt-free"]["T"])
        for m in ("ours", "fast"):
            r = (np.asarray(s[m]["energy"]) + 50.0 * np.asarray(s[m]["T"])) / opt
            got = res["objective_ratio"][fam][m]
            assert got["median"] == pytest.approx(np.median(r), rel=1e-12)
            assert got["worst"] == pytest.approx(r.max(), rel=1e-12)
            assert got["above_2x"] == int((r > 2).sum()) and got["n"] == N


def test_summary_is_the_mean_of_the_samples(result):
    _, res, md = result
    for fam in FAMS:
        for m in METHODS:
            rec, summ = res["samples"][fam][m], res["summary"][fam][m]
            assert len(rec["success"]) == N and rec["phase"] == [p for p in PHASES][:N]
            assert summ["success_rate"] == pytest.approx(100.0 * np.mean(rec["success"]))
            for key, _ in methods.COLUMNS:
                assert len(rec[key]) == N
                assert summ[key]["mean"] == pytest.approx(np.mean(rec[key]), rel=1e-12, abs=0)
                assert summ[key]["std"] == pytest.approx(np.std(rec[key]), rel=1e-12, abs=1e-300)
    pooled = np.concatenate([res["samples"][f]["ours"]["energy"] for f in FAMS])
    assert res["summary"]["all"]["ours"]["energy"]["mean"] == pytest.approx(pooled.mean(), rel=1e-12)


def test_figures_follow_the_protocol(result):
    """Hard completion makes the boundary error vanish; refinement closes the pose; fixed-T
    baselines use the generator's T; the free-T optimizer picks its own T; the duration table is
    the per-problem ratio."""
    _, res, _ = result
    for fam in FAMS:
        s = res["samples"][fam]
        assert max(s["ours"]["bnd"]) < 1e-12 and max(s["refine"]["bnd"]) < 1e-12
        np.testing.assert_allclose(s["refine"]["T"], s["ours"]["T"], rtol=1e-12)
        np.testing.assert_allclose(s["opt"]["T"], s["ours"]["T"], rtol=1e-12)
        assert any(s["refine"]["success"])
        for ok, pose, raw in zip(s["refine"]["success"], s["refine"]["pose"], s["ours"]["pose"]):
            if ok:  # converged: at the refinement tolerance (1e-10) on the same Magnus grid
                assert pose <= 1e-10 * (1 + 1e-6) and pose < raw
        assert max(s["opt"]["pose"]) < 1e-6  # the optimizer holds the pose equation
        assert all(0 < t <= T_MAX * (1 + 1e-12) for t in s["opt-free"]["T"])  # exp(log T_max) rounds
        ratio = np.asarray(s["ours"]["T"]) / np.asarray(s["opt-free"]["T"])
        assert res["duration"][fam]["T_ratio"][0] == pytest.approx(ratio.mean(), rel=1e-12)
        assert all(np.isfinite(s["ours"][k]).all() for k in ("energy", "el", "pose", "dyn", "time_s"))


def test_benchmark_problems_are_independent_and_seeded():
    a = methods.benchmark_problems("WB", 7, seed=3)
    b = methods.benchmark_problems("WB", 7, seed=3)
    c = methods.benchmark_problems("WB", 7, seed=4)
    assert len(a) == 7 and a.phase_names == ["RR"] * 3 + ["RM"] * 2 + ["MM"] * 2
    assert not bool(a.perturbed.any() or a.reversed.any()) and a.g.dtype == torch.float64
    torch.testing.assert_close(a.g, b.g, rtol=0, atol=0)
    assert not torch.allclose(a.g, c.g)
    assert float(a.xi0[:3].abs().max()) == 0.0 and float(a.xi0[5:].abs().max() + a.xiT[5:].abs().max()) > 0


def test_bad_arguments_are_reported(tmp_path, capsys):
    assert main(["bench", "methods", "--methods", "ours,magic", "--out", str(tmp_path)]) == 2
    assert "--methods" in capsys.readouterr().err
    assert main(["bench", "methods", "--families", "W9", "--out", str(tmp_path)]) == 2
    assert main(["bench", "methods", "--n", "0", "--out", str(tmp_path)]) == 2


def test_recorded_command_reproduces_the_arguments(result):
    """The command written into methods.md/json parses back to the same settings."""
    import argparse
    import shlex

    _, res, md = result
    cmd = res["command"]
    assert f"Command: `{cmd}`" in md and cmd.startswith("se3gym bench methods ")
    p = argparse.ArgumentParser()
    methods.build_parser(p)
    again = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(p.parse_args(shlex.split(cmd)[3:])).items()}
    assert again == res["settings"]


def test_worker_processes_give_the_same_figures(result, tmp_path):
    """Solver rows computed in worker processes equal the in-process ones (all but the timings)."""
    out_dir, res, _ = result
    ckpt = Path(res["settings"]["checkpoint"])
    out = tmp_path / "out"
    assert main(["bench", "methods", "--checkpoint", str(ckpt), "--n", str(N), "--families", ",".join(FAMS),
                 "--methods", "ours,opt", "--max-iter", "2", "--opt-max-iter", "2", "--threads", "1", "--traj-per-cell", "1",
                 "--workers", "2", "--out", str(out)]) == 0  # two solver tasks: a pool of two processes
    for fam in FAMS:
        par, ref = json.loads((out / "methods.json").read_text())["samples"][fam], res["samples"][fam]
        for m in ("ours", "opt"):
            for key in ("energy", "el", "bnd", "pose", "T", "dyn", "success"):
                assert par[m][key] == ref[m][key], (fam, m, key)


def test_baselines_run_at_the_generators_duration(result, tmp_path):
    """BVP-Opt and BVP-NN rows (tiny budgets) exist, use the generator's T and are measured alike."""
    _, res, _ = result
    out = tmp_path / "out"
    assert main(["bench", "methods", "--checkpoint", res["settings"]["checkpoint"], "--n", "1", "--families", "W0",
                 "--methods", "ours,bvp,pinn", "--max-iter", "1", "--pinn-steps", "2", "--threads", "1",
                 "--traj-per-cell", "1", "--out", str(out)]) == 0
    got = json.loads((out / "methods.json").read_text())
    s = got["samples"]["W0"]
    assert s["ours"]["T"] == pytest.approx(res["samples"]["W0"]["ours"]["T"][:1], rel=1e-12)
    for m in ("bvp", "pinn"):
        assert s[m]["T"] == pytest.approx(s["ours"]["T"], rel=1e-12)
        assert all(np.isfinite(s[m][k]).all() for k in ("energy", "el", "pose", "dyn", "bnd"))
    head = tables((out / "methods.md").read_text())[0]
    assert [r[1] for r in head[1:]] == ["Ours", "BVP-Opt", "BVP-NN"]


def test_merge_adds_rows_to_an_earlier_result(result, tmp_path):
    """--merge keeps the earlier rows, adds the new one, records both commands, refuses other problems."""
    import shutil

    out_dir, res, _ = result
    out = tmp_path / "out"
    shutil.copytree(out_dir, out)
    ckpt = res["settings"]["checkpoint"]
    base = ["bench", "methods", "--checkpoint", ckpt, "--families", ",".join(FAMS), "--threads", "1",
            "--traj-per-cell", "1", "--out", str(out), "--merge", "--methods", "polish,polish-free"]
    assert main(base + ["--n", str(N)]) == 0
    new = json.loads((out / "methods.json").read_text())
    assert list(new["methods"]) == ["ours", "refine", "polish", "polish-free", "fast", "opt", "opt-free"]
    assert new["commands"][0] == res["command"] and len(new["commands"]) == 2
    for fam in FAMS:
        for m in METHODS:
            assert new["samples"][fam][m] == res["samples"][fam][m]
        # same T as the generator; the energy refinement is at most the pose-only refinement's energy
        assert new["samples"][fam]["polish"]["T"] == res["samples"][fam]["ours"]["T"]
        for e_pol, e_ref in zip(new["samples"][fam]["polish"]["energy"], res["samples"][fam]["refine"]["energy"]):
            assert e_pol <= e_ref * (1 + 1e-6)
    assert "Ours + energy refinement / optimal" in (out / "methods.md").read_text()
    # merging the same rows again supersedes the earlier merge: its command is not listed twice
    assert main(base + ["--n", str(N), "--methods", "polish"]) == 0
    assert len(json.loads((out / "methods.json").read_text())["commands"]) == 3
    assert main(base + ["--n", str(N)]) == 0
    new = json.loads((out / "methods.json").read_text())
    assert new["commands"][0] == res["command"] and len(new["commands"]) == 2
    assert main(base + ["--n", str(N + 1)]) == 2  # other problems: refused, nothing written
    assert json.loads((out / "methods.json").read_text()) == new


def test_an_interrupted_run_resumes_from_its_partial_records(result, tmp_path):
    """Rows in OUT/methods.partial.json from a run with the same settings are reused, not recomputed
    (their timings come back unchanged); a finished run removes the file; other settings ignore it."""
    import argparse

    _, res, _ = result
    ckpt = res["settings"]["checkpoint"]
    out = tmp_path / "out"
    cmd = ["bench", "methods", "--checkpoint", ckpt, "--n", str(N), "--families", ",".join(FAMS), "--methods",
           "ours,opt", "--max-iter", "2", "--opt-max-iter", "2", "--threads", "1", "--traj-per-cell", "1",
           "--out", str(out)]
    p = argparse.ArgumentParser()
    methods.build_parser(p)
    cache = methods._Cache(out / "methods.partial.json", p.parse_args(cmd[2:]))
    fake = dict(res["samples"]["WC"]["opt"], time_s=[123.0] * N)
    cache.put("WC", "opt", fake)
    assert (out / "methods.partial.json").exists()
    assert main(cmd) == 0
    new = json.loads((out / "methods.json").read_text())
    assert new["samples"]["WC"]["opt"]["time_s"] == [123.0] * N  # reused
    assert new["samples"]["W0"]["opt"]["time_s"] != [123.0] * N
    assert not (out / "methods.partial.json").exists()
    other = methods._Cache(out / "methods.partial.json", p.parse_args(cmd[2:] + ["--pinn-steps", "7"]))
    cache.put("WC", "opt", fake)
    assert methods._Cache(out / "methods.partial.json", p.parse_args(cmd[2:] + ["--pinn-steps", "7"])).get("WC", "opt") is None
    assert other.get("WC", "opt") is None


def test_previous_checkpoint_rows_beside_this_runs(result, tmp_path):
    """--previous shows another checkpoint's per-problem objective rows (from its methods.json, on
    the same problems) after each family's own, and refuses other problems or the same checkpoint."""
    out_dir, res, _ = result
    other = tiny_checkpoint(tmp_path, seed=1)
    out = tmp_path / "out"
    base = ["bench", "methods", "--checkpoint", str(other), "--families", ",".join(FAMS), "--methods", "ours,opt-free",
            "--max-iter", "2", "--opt-max-iter", "2", "--threads", "1", "--traj-per-cell", "1", "--out", str(out),
            "--previous", str(out_dir / "methods.json")]
    assert main(base + ["--n", str(N)]) == 0
    new = json.loads((out / "methods.json").read_text())
    prev_sha = res["checkpoint"]["sha256"]
    assert new["previous"]["checkpoint"] == prev_sha != new["checkpoint"]["sha256"]
    ratios = tables((out / "methods.md").read_text())[-1]
    label = {m: f"{methods.METHODS[m]}, previous checkpoint `{prev_sha[:8]}`" for m in ("ours", "fast")}
    want = [[f, methods.METHODS["ours"]] for f in FAMS + ["all"]]
    want = sum(([w, [w[0], label["ours"]], [w[0], label["fast"]]] for w in want), [])
    assert [r[:2] for r in ratios[1:]] == want
    for row in ratios[1:]:
        if row[1] == label["ours"]:
            assert float(row[2]) == pytest.approx(res["objective_ratio"][row[0]]["ours"]["median"], rel=1e-3)
    assert main(base + ["--n", str(N + 1)]) == 2  # other problems
    same = [a if a != str(other) else res["settings"]["checkpoint"] for a in base]
    assert main(same + ["--n", str(N)]) == 2  # its own checkpoint


def test_the_fast_rows_label_names_the_budget():
    from se3gym.generator.plan import FAST_POLISH_ITERATIONS

    assert f"{FAST_POLISH_ITERATIONS} steps" in methods.METHODS["fast"]
