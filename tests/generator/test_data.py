"""Problem sampler: phases, limits, reversal, perturbations, scores, filtering."""
import dataclasses

import pytest
import torch

from se3gym.generator import data
from se3gym.generator.data import DataConfig, sample_problems
from se3gym.geometry import metrics, se3, so3
from se3gym.solvers import Limits

RATES = (("xi0", 0), ("xiT", 0), ("dxi0", 1), ("dxiT", 1))


def _rates(ps, name, order, cfg):
    return cfg.limits.normalized_rates(getattr(ps, name), order)


@pytest.mark.parametrize("phase", data.PHASES)
def test_phases_and_limits(phase, gen):
    cfg = DataConfig(perturbed_copies=1, boundary_fraction=0.7)
    ps = sample_problems("WCB", phase, 200, cfg, gen)
    assert len(ps) == 200 and ps.g.shape == (200, 4, 4) and ps.W.shape == (200, 6, 6)
    assert set(ps.phase_names) == {phase}
    start = (ps.xi0 != 0).any(-1) | (ps.dxi0 != 0).any(-1)
    end = (ps.xiT != 0).any(-1) | (ps.dxiT != 0).any(-1)
    if phase == "RR":
        assert not start.any() and not end.any()
    elif phase == "MM":
        assert start.all() and end.all()
    else:  # exactly one end moves, and both choices occur
        assert (start ^ end).all()
        assert start.any() and end.any()
    # a moving end has both twist and twist derivative drawn
    for x, dx in ((ps.xi0, ps.dxi0), (ps.xiT, ps.dxiT)):
        assert torch.equal((x != 0).any(-1), (dx != 0).any(-1))
    for name, order in RATES:
        r = _rates(ps, name, order, cfg)
        assert float(r.max()) <= cfg.boundary_fraction * (1 + 1e-12)
    if phase != "RR":  # the draws fill the ball: some reach most of its radius
        assert float(_rates(ps, "xi0", 0, cfg).max()) > 0.6 * cfg.boundary_fraction
    # relative poses are poses; translations in the ball
    assert bool(se3.is_pose(ps.g).all())
    assert float(ps.g[:, :3, 3].norm(dim=-1).max()) <= cfg.translation_scale * (1 + 1e-6)
    # scores
    torch.testing.assert_close(ps.score_metric, metrics.condition_number(ps.W))
    assert bool((ps.score_metric <= cfg.max_condition).all())
    assert bool((ps.score_rate >= 0).all()) and bool((ps.score_rate <= 2 + 1e-9).all())
    if phase == "RR":
        assert bool((ps.score_rate == 0).all())
    assert bool((ps.T_hint > 0).all()) and bool((ps.T_hint <= cfg.limits.T_max).all())


def test_box_region_and_uniform_rotations(gen):
    cfg = DataConfig(translation_region="box", translation_scale=2.0, reverse_pairs=False, perturbed_copies=0)
    ps = sample_problems("W0", "RR", 4000, cfg, gen)
    d = ps.g[:, :3, 3]
    assert float(d.abs().max()) <= 2.0 and float(d.abs().max()) > 1.9
    # Haar measure: the rotation angle has density (1 - cos t)/pi, mean pi/2 + 2/pi
    angle = so3.log(ps.g[:, :3, :3]).norm(dim=-1)
    assert abs(float(angle.mean()) - (torch.pi / 2 + 2 / torch.pi)) < 0.03


def test_reversal_is_exact(gen):
    cfg = DataConfig(perturbed_copies=0)
    ps = sample_problems("WC", "MM", 20, cfg, gen)
    fwd, rev = ps[torch.arange(0, 20, 2)], ps[torch.arange(1, 20, 2)]
    assert bool(rev.reversed.all()) and not bool(fwd.reversed.any())
    torch.testing.assert_close(rev.g @ fwd.g, torch.eye(4, dtype=ps.g.dtype).expand(10, 4, 4), atol=1e-12, rtol=0)
    torch.testing.assert_close(rev.xi0, -fwd.xiT, rtol=0, atol=0)
    torch.testing.assert_close(rev.xiT, -fwd.xi0, rtol=0, atol=0)
    torch.testing.assert_close(rev.dxi0, fwd.dxiT, rtol=0, atol=0)
    torch.testing.assert_close(rev.dxiT, fwd.dxi0, rtol=0, atol=0)
    torch.testing.assert_close(rev.W, fwd.W, rtol=0, atol=0)
    torch.testing.assert_close(rev.score_rate, fwd.score_rate)


def test_perturbed_copies_are_small_and_keep_the_phase(gen):
    cfg = DataConfig(perturbed_copies=2, reverse_pairs=False)
    ps = sample_problems("WB", "RM", 30, cfg, gen)
    assert ps.perturbed.tolist() == [False, True, True] * 10
    base, copy = ps[torch.arange(0, 30, 3)], ps[torch.arange(1, 30, 3)]
    torch.testing.assert_close(copy.W, base.W, rtol=0, atol=0)
    step = se3.log(se3.inverse(base.g) @ copy.g)
    assert 0 < float(step.norm(dim=-1).max()) < 0.2
    for name, order in RATES:  # rest ends stay exactly at rest, moving ends move a little
        a, b = getattr(base, name), getattr(copy, name)
        rest = (a == 0).all(-1)
        assert bool((b[rest] == 0).all())
        b_w, b_v = cfg.limits.bounds(order)
        scale = torch.tensor([b_w] * 3 + [b_v] * 3, dtype=a.dtype)
        rel = ((a - b)[~rest] / scale).abs()  # noise std is perturb_twist of the bound
        assert 0 < float(rel.max()) < 6 * cfg.perturb_twist
    rel = copy.T_hint / base.T_hint - 1
    assert float(rel.abs().max()) <= cfg.perturb_time + 1e-12 and float(rel.abs().max()) > 0


def test_group_layout_and_truncation(gen):
    ps = sample_problems("W0", "MM", 7, DataConfig(perturbed_copies=1), gen)
    assert ps.group.tolist() == [0, 0, 0, 0, 1, 1, 1]
    assert ps.reversed.tolist() == [False, True, False, True, False, True, False]
    assert ps.perturbed.tolist() == [False, False, True, True, False, False, True]


def test_ill_conditioned_metrics_are_filtered(gen):
    cfg = DataConfig(max_condition=60.0)
    ps = sample_problems("WCB", "RR", 100, cfg, gen)
    assert float(ps.score_metric.max()) <= 60.0
    unfiltered = metrics.sample("WCB", 200, generator=gen)
    assert float(metrics.condition_number(unfiltered).max()) > 60.0  # the filter did something


def test_seed_determinism_and_dtype(gen):
    a = sample_problems("WC", "MM", 12, generator=torch.Generator().manual_seed(5))
    b = sample_problems("WC", "MM", 12, generator=torch.Generator().manual_seed(5))
    c = sample_problems("WC", "MM", 12, generator=torch.Generator().manual_seed(6))
    for k, v in a.tensors().items():
        assert torch.equal(v, b.tensors()[k]), k
    assert not torch.equal(a.g, c.g)
    f = sample_problems("WH", "RM", 6, generator=gen, dtype=torch.float32)
    assert f.g.dtype == f.W.dtype == f.xi0.dtype == torch.float32


def test_bad_input(gen):
    with pytest.raises(ValueError, match="family"):
        sample_problems("WX", "RR", 4, generator=gen)
    with pytest.raises(ValueError, match="phase"):
        sample_problems("W0", "RX", 4, generator=gen)
    with pytest.raises(ValueError, match="boundary_fraction"):
        DataConfig(boundary_fraction=1.5)
    with pytest.raises(ValueError, match="split_fractions"):
        DataConfig(split_fractions=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="translation_region"):
        DataConfig(translation_region="sphere")
    with pytest.raises(ValueError, match="v_max"):
        Limits(v_max=-1.0)


def test_config_round_trip():
    cfg = DataConfig(limits=Limits(v_max=1.5, lambda_d=(0.9, 0.8)), perturbed_copies=3)
    assert DataConfig.from_dict(cfg.as_dict()) == cfg
    assert dataclasses.replace(cfg, perturbed_copies=0).group_size == 2


def test_reversed_plan_retraces_the_poses(gen):
    from se3gym.generator.data import reverse_twist
    from se3gym.trajectory import TwistPolynomial

    T = torch.tensor([1.5, 2.5], dtype=torch.float64)
    plan = TwistPolynomial.from_normalized(torch.randn(2, 6, 9, generator=gen, dtype=torch.float64), T)
    rev = reverse_twist(plan)
    t = torch.tensor([[0.0, 0.3, 1.1], [0.2, 0.7, 2.5]], dtype=torch.float64)
    torch.testing.assert_close(rev.twist(t), -plan.twist(T[:, None] - t), rtol=0, atol=1e-12)
    torch.testing.assert_close(rev.twist(t, order=1), plan.twist(T[:, None] - t, order=1), rtol=0, atol=1e-11)
    G, G_rev = plan.poses(64), rev.poses(64)
    # the reversed plan from I passes through g(T)^-1 g(T - t_k) (Magnus-4 is time-symmetric)
    expect = se3.inverse(G[:, -1])[:, None] @ G.flip(1)
    torch.testing.assert_close(G_rev, expect, rtol=0, atol=1e-12)
    # and its boundary data are the reversed problem's
    ps_b = data.reverse({"g": G[:, -1], "xi0": plan.twist(torch.zeros(2, 1, dtype=torch.float64))[:, 0],
                         "xiT": plan.twist(T[:, None])[:, 0],
                         "dxi0": plan.twist(torch.zeros(2, 1, dtype=torch.float64), 1)[:, 0],
                         "dxiT": plan.twist(T[:, None], 1)[:, 0], "W": None, "T_hint": T})
    torch.testing.assert_close(ps_b["xi0"], rev.twist(torch.zeros(2, 1, dtype=torch.float64))[:, 0], rtol=0, atol=1e-12)
    torch.testing.assert_close(ps_b["dxiT"], rev.twist(T[:, None], 1)[:, 0], rtol=0, atol=1e-11)
    torch.testing.assert_close(ps_b["g"], G_rev[:, -1], rtol=0, atol=1e-12)
