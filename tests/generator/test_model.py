import pytest
import torch

from se3gym.generator.model import GeneratorConfig, features, n_outputs
from se3gym.generator.network import N_FEATURES, TOKENS
from se3gym.geometry import metrics, se3

from _gen_helpers import problems, tiny_model


def test_features_layout(dtype):
    ps = problems("WC", "MM", 5, dtype=dtype)
    bd = ps.boundary()
    f = features(bd, ps.W)
    assert f.shape == (5, N_FEATURES) and f.dtype == dtype
    g = bd.relative()
    torch.testing.assert_close(f[:, 0:6], g[:, :3, :2].reshape(5, 6))
    torch.testing.assert_close(f[:, 6:9], g[:, :3, 3])
    torch.testing.assert_close(f[:, 9:15], se3.log(g))
    torch.testing.assert_close(f[:, 15:39], torch.cat((ps.xi0, ps.xiT, ps.dxi0, ps.dxiT), -1))
    torch.testing.assert_close(f[:, 39:], metrics.embed(ps.W))
    assert TOKENS[-1][1] == N_FEATURES


@pytest.mark.parametrize("variant", ["hard", "start", "soft"])
def test_variants_and_boundary_data(variant, dtype):
    """hard meets the twist data at both ends exactly, start at the start only; shapes and dtype."""
    model = tiny_model(variant, perturb=0.05).to(torch.float64)
    ps = problems("WCB", "MM", 6, dtype=dtype)
    bd = ps.boundary()
    poly, out = model(bd, ps.W)
    assert poly.shape == (6,) and poly.dtype == dtype and poly.degree == 12
    assert out["c"].shape == (6, 6, n_outputs(variant, 12, 3))
    ends = torch.tensor([0.0, 1.0], dtype=dtype)
    x0, x1 = poly.twist(tau=ends, order=0).unbind(-2)
    d0, d1 = poly.twist(tau=ends, order=1).unbind(-2)
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-9)
    if variant in ("hard", "start"):
        torch.testing.assert_close(x0, ps.xi0, **tol)
        torch.testing.assert_close(d0, ps.dxi0, **tol)
    if variant == "hard":
        torch.testing.assert_close(x1, ps.xiT, **tol)
        torch.testing.assert_close(d1, ps.dxiT, **tol)
    else:
        assert float((x1 - ps.xiT).detach().abs().max()) > 1e-3  # the end is not enforced
    assert bool(((poly.T > 0) & (poly.T <= model.cfg.limits.T_max)).all())


def test_untrained_model_starts_at_the_prior():
    """With the heads' small initialisation the plan is close to the flat guess at the duration
    hint (tau head bias 0): the structured prior, not a random trajectory."""
    from se3gym.generator.prior import flat_free
    from se3gym.trajectory import complete

    model = tiny_model().double()
    ps = problems("W0", "RR", 4)
    bd = ps.boundary()
    with torch.no_grad():
        poly, _ = model(bd, ps.W)
    T_hint = model.cfg.limits.duration_hint(bd.relative())
    assert float((poly.T - T_hint).abs().max()) < 0.05 * float(T_hint.max())
    ref = complete(flat_free(bd, poly.T, 3, 12), bd, poly.T, 3)
    scale = float(ref.normalized.abs().max())
    assert float((poly.normalized - ref.normalized).abs().max()) < 0.05 * scale


def test_gradients_reach_the_network():
    model = tiny_model().train()
    ps = problems("WH", "MM", 4, dtype=torch.float32)
    poly, _ = model(ps.boundary(), ps.W)
    (poly.normalized.square().sum() + poly.T.sum()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.net.parameters())


@pytest.mark.parametrize("kw, msg", [
    ({"variant": "mixed"}, "variant"), ({"degree": 13}, "degree"), ({"n_steps": 0}, "n_steps"),
    ({"c_scale": -1.0}, "c_scale"),
])
def test_bad_config(kw, msg):
    with pytest.raises(ValueError, match=msg):
        GeneratorConfig.make(**kw)


def test_config_round_trip_and_n_out_check():
    cfg = GeneratorConfig.make(variant="soft", degree=10, network={"width": 64, "heads": 2})
    assert cfg.network.n_out == 11
    assert GeneratorConfig.from_dict(cfg.to_dict()) == cfg
    from se3gym.generator.network import NetworkConfig

    with pytest.raises(ValueError, match="n_out"):
        GeneratorConfig(network=NetworkConfig(n_out=5))
    with pytest.raises(ValueError, match="unknown generator config"):
        GeneratorConfig.from_dict({**cfg.to_dict(), "colour": 1})
