"""Tiny fine-tuning runs: stage 2 lowers its loss, the anchor holds plans near stage 1's, snapshots
resume exactly, the CLI runs both stages and the evaluation."""
import dataclasses
import json

import pytest
import torch

from _finetune_helpers import params, tiny_generator
from finetune.data import sample_quad_problems
from finetune.penalties import anchor
from finetune.stage1 import FinetuneConfig, Stage1Config, train_stage1
from finetune.stage2 import QuadPenaltyConfig, Stage2Config, Stage2Objective, train_stage2
from se3gym.generator import Generator
from se3gym.generator.losses import LossConfig

LOSS = LossConfig(el_points=10, el_batch=4, n_steps=8, dyn_points=10)
QUAD = QuadPenaltyConfig(points=8, anchor_points=8)


@pytest.fixture(scope="module")
def init(tmp_path_factory):
    return str(tiny_generator(tmp_path_factory.mktemp("ft") / "init.pt"))


def fcfg(init, out, **kw):
    base = dict(init=init, steps=4, batch=8, eval_every=2, n_val=6, out_dir=str(out / "run"),
                export=str(out / "export.pt"), progress=False, threads=1, warmup=1)
    return FinetuneConfig(**{**base, **kw})


def fixed_set():
    return sample_quad_problems(24, params(), seed=4242, dtype=torch.float32)


def stage2_loss(gen, ref, batch, loss=LOSS, quad=QUAD):
    obj = Stage2Objective(gen, loss, quad, ref, params())
    with torch.no_grad():
        plan, _ = gen(batch.boundary(), batch.W)
        return obj(plan, batch, 0)[1]


def test_stage2_lowers_its_loss(init, tmp_path):
    ref = Generator.load(init)
    batch = fixed_set()
    # the alignment term weighted up (its multiplier starts at 1e3), no EL term: a 15-step run with
    # fresh draws each step must lower the stage-2 loss (same multipliers) on a fixed held-out set
    loss = dataclasses.replace(LOSS, w_el=0.0)
    quad = dataclasses.replace(QUAD, lambda0={k: 0.0 if k == "end_attitude" else 1e3 for k in QUAD.lambda0})
    before = stage2_loss(Generator.load(init), ref, batch, loss, quad)
    cfg = Stage2Config(finetune=fcfg(init, tmp_path, steps=15, batch=16, lr=1e-4, eval_every=15), loss=loss, quad=quad)
    _, gen = train_stage2(cfg, resume=False, log=lambda *_: None)
    after = stage2_loss(gen, ref, batch, loss, quad)
    assert after["loss"] < before["loss"] - 0.1, (before["loss"], after["loss"])
    assert after["align"] < before["align"], (before["align"], after["align"])
    saved = Generator.load(tmp_path / "export.pt")
    assert saved.meta["stage"] == "stage2" and saved.meta["step"] == 15


def test_duration_term_adds_the_relative_duration_change(init, tmp_path):
    ref = Generator.load(init)
    other = Generator.load(tiny_generator(tmp_path / "other.pt", seed=3))  # another net: other durations
    batch = fixed_set()
    off = stage2_loss(other, ref, batch)
    on = stage2_loss(other, ref, batch, quad=dataclasses.replace(QUAD, w_duration=1.0e4))
    with torch.no_grad():
        T, T_ref = other(batch.boundary(), batch.W)[0].T, ref(batch.boundary(), batch.W)[0].T
    expected = 1.0e4 * float(((T - T_ref) / T_ref).square().mean())
    assert expected > 0.1
    assert on["loss"] - off["loss"] == pytest.approx(expected, rel=1e-3)  # (float32 losses)
    assert off["duration_change"] == pytest.approx(float(((T - T_ref) / T_ref).abs().mean()), rel=1e-5)
    with pytest.raises(ValueError, match="w_duration"):
        QuadPenaltyConfig(w_duration=-1.0)


def test_anchor_keeps_plans_near_stage1(init, tmp_path):
    ref = Generator.load(init)
    batch = fixed_set()
    dist = {}
    for w in (0.0, 1.0e3):
        q = dataclasses.replace(QUAD, w_anchor=w, lambda0={k: 0.0 if k == "end_attitude" else 1e3 for k in QUAD.lambda0})
        cfg = Stage2Config(finetune=fcfg(init, tmp_path / str(w), steps=10, batch=16, lr=1e-2, eval_every=10),
                           loss=LOSS, quad=q)
        _, gen = train_stage2(cfg, resume=False, log=lambda *_: None)
        with torch.no_grad():
            p, _ = gen(batch.boundary(), batch.W)
            r, _ = ref(batch.boundary(), batch.W)
            dist[w] = float(anchor(p, r, batch.W).mean())
    assert dist[1.0e3] < 0.5 * dist[0.0], dist


def test_resume_continues_exactly(init, tmp_path):
    full = Stage1Config(finetune=fcfg(init, tmp_path / "a"), loss=LOSS)
    train_stage1(full, resume=False, log=lambda *_: None)
    part = Stage1Config(finetune=fcfg(init, tmp_path / "b", stop_after=2), loss=LOSS)
    train_stage1(part, resume=False, log=lambda *_: None)
    assert not (tmp_path / "b" / "export.pt").exists()  # stopped early: no export yet
    msgs = []
    train_stage1(dataclasses.replace(part, finetune=dataclasses.replace(part.finetune, stop_after=0)), log=msgs.append)
    assert any("resumed" in m and "step 2" in m for m in msgs)
    a = torch.load(tmp_path / "a" / "export.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "b" / "export.pt", weights_only=True)["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert not list((tmp_path / "b" / "run").glob("*.tmp"))


TOML = """
[finetune]
init = "{init}"
export = "{export}"
out_dir = "{out}"
steps = 2
batch = 8
eval_every = 2
n_val = 6
warmup = 1
threads = 1
[loss]
el_points = 10
el_batch = 4
n_steps = 8
dyn_points = 10
lambda0 = {{ pose = 5.0 }}
[data]
T_range = [2.0, 3.0]
{extra}
"""


def test_cli_stage1_stage2_eval(init, tmp_path, capsys):
    from se3gym.cli import main

    with pytest.raises(SystemExit) as e:
        main(["finetune", "--help"])
    assert e.value.code == 0
    s1, s2 = tmp_path / "s1.pt", tmp_path / "s2.pt"
    (tmp_path / "a.toml").write_text(TOML.format(init=init, export=s1, out=tmp_path / "r1", extra=""))
    (tmp_path / "b.toml").write_text(TOML.format(init="missing.pt", export=s2, out=tmp_path / "r2",
                                                 extra="[quad]\npoints = 8\nlambda0 = { align = 50.0 }"))
    assert main(["finetune", "stage1", "--config", str(tmp_path / "a.toml"), "--no-progress"]) == 0
    assert main(["finetune", "stage2", "--config", str(tmp_path / "b.toml"), "--no-progress"]) == 2  # init missing
    assert main(["finetune", "stage2", "--config", str(tmp_path / "b.toml"), "--init", str(s1), "--no-progress"]) == 0
    g2 = Generator.load(s2)
    assert g2.meta["stage"] == "stage2" and g2.meta["anchor"] == str(s1) and g2.meta["quad"]["lambda0"]["align"] == 50.0
    capsys.readouterr()
    assert main(["finetune", "eval", "--pretrained", init, "--stage1", str(s1), "--stage2", str(s2),
                 "--problems", "8", "--waypoints", "2", "--agile-courses", "3", "--agility", "2", "--sweep", "1,3",
                 "--sweep-courses", "2", "--out-dir", str(tmp_path / "res"), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(payload["results"]) == {"pretrained", "stage1", "stage2"}
    saved = json.loads((tmp_path / "res" / "finetune.json").read_text())
    ag = saved["agile"]["results"]["stage2"]
    assert ag["courses"] == 3 and 0 <= ag["crash_rate"] <= 1 and ag["agility"] == 2.0
    assert set(saved["agile"]["targets"]) >= {"mean_speed_ge_1_5", "stage2_no_crash", "attitude_error_5x_lower"}
    sweep = saved["sweep"]["results"]
    assert set(sweep) == {"pretrained", "stage1", "stage2"} and [r["agility"] for r in sweep["stage1"]] == [1.0, 3.0]
    md = (tmp_path / "res" / "finetune.md").read_text()
    assert "## Agile flights (agility 2" in md and "## Speed sweep" in md
    assert (tmp_path / "res" / "finetune_sweep.png").read_bytes()[:4] == b"\x89PNG"
    assert "Problems drawn at agility 1 " in md and "tilt <= 30 deg" in md  # the gentle default
    # held-out problems and violation limits from a stage-2 config: the agile ones
    assert main(["finetune", "eval", "--pretrained", init, "--problems", "6", "--waypoints", "--agile-courses", "0",
                 "--sweep", "none", "--config", "assets/configs/finetune_stage2_agile.toml",
                 "--out-dir", str(tmp_path / "res3")]) == 0
    agile = json.loads((tmp_path / "res3" / "finetune.json").read_text())
    assert agile["data"]["agility"] == pytest.approx(3.5) and agile["limits"]["omega_max"] == 12.0
    assert "Problems drawn at agility 3.5 " in (tmp_path / "res3" / "finetune.md").read_text()
    assert main(["finetune", "eval", "--pretrained", init, "--problems", "2", "--waypoints", "--sweep", "1,-2",
                 "--out-dir", str(tmp_path / "res2")]) == 2  # a bad agility is refused up front
    fl = payload["results"]["stage2"]["flight"]
    assert fl["courses"] == 1 and fl["flights"][0]["waypoints"] == 2
    assert "align_reduction" in payload["targets"]
    assert (tmp_path / "res" / "finetune.md").read_text().startswith("# Quadrotor fine-tuning")
    (tmp_path / "bad.toml").write_text("[nope]\n")
    assert main(["finetune", "stage1", "--config", str(tmp_path / "bad.toml")]) == 2
    # --regime sprint: the sprint config's problems, sprint courses, results under their own name;
    # --extra adds a model beside them
    capsys.readouterr()
    assert main(["finetune", "eval", "--regime", "sprint", "--pretrained", init, "--stage1", str(s1), "--stage2", str(s2),
                 "--extra", f"other={s1}", "--problems", "6", "--agile-courses", "2", "--agility", "4",
                 "--sweep", "4", "--sweep-courses", "1", "--aligned", "--waypoint-attitude", "level",
                 "--out-dir", str(tmp_path / "sp")]) == 0
    sp = json.loads((tmp_path / "sp" / "finetune_sprint.json").read_text())
    assert set(sp["results"]) == {"pretrained", "stage1", "stage2", "other"} and sp["waypoints"] == []
    # --aligned: the pretrained model and stage 2 flown with thrust-aligned plans beside them, stage 2
    # so under realistic physics too; --waypoint-attitude level for every model (sprint's own: thrust)
    assert {"pretrained, aligned", "stage2, aligned", "stage2, aligned (realistic)"} <= set(sp["agile"]["results"])
    assert sp["agile"]["waypoint_attitude"] == "level"
    assert {r["waypoint_attitude"] for r in sp["agile"]["results"].values()} == {"level"}
    assert sp["agile"]["results"]["stage2, aligned (realistic)"]["physics"] == "realistic"
    assert sp["agile"]["results"]["stage2, aligned"]["aligned"] and not sp["agile"]["results"]["stage2"]["aligned"]
    assert {"aligned_attitude_error_ratio", "aligned_vs_pretrained_aligned_ratio"} <= set(sp["agile"]["targets"])
    # with a sweep, the same-speed comparison (the pretrained sweep read at stage 2's own speed)
    assert {"attitude_error_ratio_same_speed", "aligned_attitude_error_ratio_same_speed"} <= set(sp["agile"]["targets"])
    assert set(sp["sweep"]["results"]) == {"pretrained", "stage1", "stage2", "other", "stage2, aligned"}
    assert sp["agile"]["regime"] == "sprint" and sp["agile"]["results"]["stage2"]["smooth"] is True
    assert sp["data"]["length_unit"] == 0.5
    md = (tmp_path / "sp" / "finetune_sprint.md").read_text()
    assert "(sprint chain)" in md and "## Sprint flights (agility 4" in md and "legs 1-1.5 m" in md
    assert "--waypoint-attitude level --no-align" in md and "| fallbacks |" in md
    assert main(["finetune", "eval", "--extra", "bad", "--out-dir", str(tmp_path / "x")]) == 2
    capsys.readouterr()
    assert main(["finetune", "eval", "--pretrained", init, "--aligned", "--agile-courses", "0", "--sweep", "none",
                 "--out-dir", str(tmp_path / "y")]) == 2
    assert "aligned flights need agile courses" in capsys.readouterr().err


def test_shipped_configs_parse():
    from finetune.stage1 import load_stage1
    from finetune.stage2 import load_stage2
    from se3gym.paths import ASSETS

    c1 = load_stage1(ASSETS / "configs" / "finetune_stage1.toml")
    c2 = load_stage2(ASSETS / "configs" / "finetune_stage2.toml")
    # the shipped configs start from the shipped models and never export over them (runs/...)
    assert c1.finetune.init == "assets/generator.pt" and c2.finetune.init == "assets/generator_quad_stage1.pt"
    for c in (c1, c2):
        assert c.finetune.export.startswith("runs/") and c.finetune.out_dir.startswith("runs/")
    assert c2.quad.lambda0["align"] > c2.quad.lambda0["rate"]


def test_later_terms_are_off_unless_a_config_sets_them(tmp_path):
    """A stage-2 config written before the rotor and body-rate terms existed trains what it did."""
    from finetune.stage2 import LATER_TERMS, load_stage2

    (tmp_path / "old.toml").write_text("[quad]\nlambda0 = { align = 50.0 }\n")
    q = load_stage2(tmp_path / "old.toml").quad
    for term in LATER_TERMS:
        assert q.lambda0[term] == q.rho[term] == q.eta[term] == 0.0, term
    assert q.lambda0["align"] == 50.0 and q.lambda0["rate"] == 100.0 and QuadPenaltyConfig().lambda0["rotor"] == 0.0
    with pytest.raises(ValueError, match="rotor_margin"):
        QuadPenaltyConfig(rotor_margin=0.0)


def test_sprint_configs_and_the_shipped_chains_terms():
    """The sprint chain (0.5 m unit) turns the rotor and body-rate terms on and holds the durations;
    the configs of the models shipped before those terms existed keep them off, so they still make
    those models."""
    from finetune.stage1 import load_stage1
    from finetune.stage2 import load_stage2
    from se3gym.paths import ASSETS

    cfgs = ASSETS / "configs"
    s1 = load_stage1(cfgs / "finetune_stage1_sprint.toml")
    assert s1.data.units.length == 0.5 and s1.data.displacement == 1.5
    for name in ("finetune_stage2_sprint.toml", "finetune_stage2_sprint_tighten.toml"):
        c = load_stage2(cfgs / name)
        assert c.data == s1.data
        assert c.quad.lambda0["rotor"] > 0 and c.quad.lambda0["align_rate"] > 0 and c.quad.w_duration > 0
        assert c.quad.lambda0["end_attitude"] == c.quad.rho["end_attitude"] == 0.0  # (the shipped chain had none)
        assert c.finetune.export.startswith("runs/")
    for name in ("finetune_stage2.toml", "finetune_stage2_tighten.toml", "finetune_stage2_agile.toml",
                 "finetune_stage2_agile_tighten.toml", "finetune_stage2_agile_pose.toml"):
        q = load_stage2(cfgs / name).quad
        for term in ("rotor", "align_rate", "end_rate", "end_attitude"):
            assert q.lambda0[term] == q.rho[term] == q.eta[term] == 0.0, (name, term)
        assert q.w_duration == 0.0


def test_end_attitude_is_the_squared_terminal_angle():
    """A constant yaw rate w for T seconds ends rotated by w T about z: against a goal at I the term
    is (w T)^2, against the goal Rz(w T) it is 0 (whatever the translation does)."""
    from finetune.stage2 import end_attitude
    from se3gym.geometry import se3
    from se3gym.trajectory import Boundary, TwistPolynomial

    T, w = 2.0, 0.3
    coeffs = torch.zeros(2, 6, 1, dtype=torch.float64)  # a constant body twist: yaw rate w, forward 0.5 m/s
    coeffs[:, 2, 0], coeffs[:, 3, 0] = w, 0.5
    poly = TwistPolynomial(coeffs, T)
    I = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    goal = se3.exp(torch.tensor([[0, 0, 0, 0, 0, 0], [0, 0, w * T, 0, 0, 0]], dtype=torch.float64))
    z = torch.zeros(2, 6, dtype=torch.float64)
    bd = Boundary(I, goal, z, z, z, z)
    c = end_attitude(poly, bd, n_steps=8)
    torch.testing.assert_close(c, torch.tensor([(w * T) ** 2, 0.0], dtype=torch.float64), rtol=1e-10, atol=1e-12)


def test_end_attitude_term_lowers_the_terminal_angle(init, tmp_path):
    """With the end_attitude multiplier on (the only quadrotor term), a short run ends with a mean
    terminal attitude error on a fixed held-out set well below an equal run without it, and not far
    above where it started (the run without it drifts)."""
    ref = Generator.load(init)
    batch = fixed_set()
    start = stage2_loss(ref, ref, batch)["end_attitude_deg"]
    loss = dataclasses.replace(LOSS, w_el=0.0)
    got = {}
    for on in (False, True):
        lam = {k: 0.0 for k in QUAD.lambda0}
        lam["end_attitude"] = 1e3 if on else 0.0
        quad = dataclasses.replace(QUAD, lambda0=lam, rho={k: 0.0 for k in QUAD.rho}, w_anchor=0.0)
        cfg = Stage2Config(finetune=fcfg(init, tmp_path / str(on), steps=15, batch=16, lr=1e-3, eval_every=15),
                           loss=loss, quad=quad)
        _, gen = train_stage2(cfg, resume=False, log=lambda *_: None)
        got[on] = stage2_loss(gen, ref, batch, loss, quad)["end_attitude_deg"]
    assert got[True] < 0.5 * got[False] and got[True] < 2.0 * start, (start, got)


def test_resume_refuses_a_snapshot_of_other_settings(init, tmp_path):
    """A snapshot left in out_dir by a run with other settings (an old experiment) is refused,
    naming the setting; the run's length and its reporting may change (a run is extended so)."""
    part = Stage1Config(finetune=fcfg(init, tmp_path, stop_after=2), loss=LOSS)
    train_stage1(part, resume=False, log=lambda *_: None)
    other = dataclasses.replace(part, finetune=dataclasses.replace(part.finetune, stop_after=0, lr=3e-4))
    with pytest.raises(ValueError, match=r"other settings: finetune\.lr: 0\.0001 != 0\.0003.*--no-resume"):
        train_stage1(other, log=lambda *_: None)
    with pytest.raises(ValueError, match=r"loss\.w_energy"):
        train_stage1(dataclasses.replace(part, loss=dataclasses.replace(LOSS, w_energy=2.0)), log=lambda *_: None)
    msgs = []
    longer = dataclasses.replace(part, finetune=dataclasses.replace(part.finetune, stop_after=0, steps=6, eval_every=3))
    train_stage1(longer, log=msgs.append)
    assert any("resumed" in m and "step 2" in m for m in msgs)
    assert Generator.load(tmp_path / "export.pt").meta["step"] == 6


def test_resume_accepts_a_snapshot_older_than_an_off_setting(init, tmp_path):
    """A stage-2 snapshot written before a term existed (its meta lacks the term's keys) resumes when
    the run has that term off: it trains what the snapshot's run did. With the term on it is refused.
    A fresh start (--no-resume) moves the old log aside instead of appending to it."""
    from se3gym.generator import checkpoint as ckpt

    part = Stage2Config(finetune=fcfg(init, tmp_path, stop_after=2), loss=LOSS, quad=QUAD)
    train_stage2(part, resume=False, log=lambda *_: None)
    last = tmp_path / "run" / "last.pt"
    snap = ckpt.read(last)
    for k in ("lambda0", "rho", "eta", "lambda_max"):
        snap["meta"]["quad"][k].pop("end_attitude")
    snap["multipliers"]["quad"].pop("end_attitude")
    ckpt.atomic_save(snap, last)
    on = dataclasses.replace(QUAD, lambda0={**QUAD.lambda0, "end_attitude": 10.0})
    with pytest.raises(ValueError, match=r"quad\.lambda0\.end_attitude: '<missing>' != 10\.0"):
        train_stage2(dataclasses.replace(part, quad=on), log=lambda *_: None)
    msgs = []
    train_stage2(dataclasses.replace(part, finetune=dataclasses.replace(part.finetune, stop_after=0)), log=msgs.append)
    assert any("resumed" in m and "step 2" in m for m in msgs)
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    train_stage2(part, resume=False, log=lambda *_: None)
    assert (tmp_path / "run" / "log.old.csv").read_text().splitlines() == rows
    assert (tmp_path / "run" / "log.csv").read_text().splitlines()[0] == rows[0]  # a new header
