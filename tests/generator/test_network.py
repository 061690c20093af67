import pytest
import torch

from se3gym.generator.network import N_FEATURES, NetworkConfig, TrajectoryNet


@pytest.mark.parametrize("cond", ["film", "lowrank"])
@pytest.mark.parametrize("batch", [(), (1,), (5,), (2, 3)])
def test_shapes(cond, batch):
    net = TrajectoryNet(NetworkConfig(n_out=9, width=32, depth=2, cond=cond, heads=2))
    c_f, tau = net(torch.randn(*batch, N_FEATURES))
    assert c_f.shape == (*batch, 6, 9)
    assert tau.shape == batch


@pytest.mark.parametrize("cond", ["film", "lowrank"])
def test_metric_conditions_output(cond):
    """Changing only the metric features changes the prediction (after a step of training moves
    the zero-initialized conditioning weights), and the batch is processed row by row."""
    torch.manual_seed(0)
    net = TrajectoryNet(NetworkConfig(n_out=4, width=32, depth=2, cond=cond, heads=2))
    for p in net.parameters():
        p.data.add_(0.1 * torch.randn_like(p))
    x = torch.randn(2, N_FEATURES)
    x2 = x.clone()
    x2[:, 39:] += 1.0
    c1, _ = net(x)
    c2, _ = net(x2)
    assert (c1 - c2).abs().max() > 1e-4
    c_row, _ = net(x[:1])
    torch.testing.assert_close(c_row, c1[:1], rtol=1e-5, atol=1e-6)


def test_gradients_reach_all_parameters():
    net = TrajectoryNet(NetworkConfig(n_out=3, width=16, depth=2, heads=2))
    c_f, tau = net(torch.randn(8, N_FEATURES))
    (c_f.square().sum() + tau.sum()).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    assert not missing


def test_input_normalization():
    net = TrajectoryNet(NetworkConfig(n_out=3, width=16, depth=1, heads=2))
    f = 3.0 + 2.0 * torch.randn(1000, N_FEATURES)
    net.set_input_normalization(f)
    z = (f - net.input_shift) / net.input_scale
    assert z.mean(0).abs().max() < 1e-4
    assert (z.std(0) - 1).abs().max() < 1e-3


@pytest.mark.parametrize(
    "kw, msg",
    [({"cond": "attention"}, "cond"), ({"attn_dim": 30, "heads": 4}, "divisible"), ({"depth": 0}, "depth")],
)
def test_bad_config(kw, msg):
    with pytest.raises(ValueError, match=msg):
        NetworkConfig(n_out=3, **kw)


def _perturbed(cond="film", dtype=torch.float64):
    torch.manual_seed(1)
    net = TrajectoryNet(NetworkConfig(n_out=4, width=32, depth=3, cond=cond, heads=4, attn_dim=16)).to(dtype)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return net


def test_written_out_attention_equals_torch_multihead_attention():
    """``_attend`` (block-diagonal token layer, attention by hand) is the map of
    ``nn.MultiheadAttention`` on the stacked token projections, with gradients and without."""
    from se3gym.generator.network import TOKENS

    net = _perturbed()
    x = torch.randn(7, N_FEATURES, dtype=torch.float64)
    h = torch.randn(7, 32, dtype=torch.float64)
    tokens = torch.stack([p(x[:, a:b]) for p, (a, b) in zip(net.token_proj, TOKENS)], 1) + net.token_pos
    att, _ = net.attn(net.query(h)[:, None, :], tokens, tokens, need_weights=False)
    want = net.attn_norm(h + net.attn_out(att[:, 0]))
    torch.testing.assert_close(net._attend(h, x), want, rtol=1e-12, atol=1e-12)
    with torch.no_grad():
        torch.testing.assert_close(net._attend(h, x), want.detach(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("cond", ["film", "lowrank"])
def test_inference_caches_follow_in_place_weight_changes(cond):
    """The fused parameter copies used without autograd are rebuilt when a weight changes (an
    optimizer step, ``load_state_dict``): no-grad outputs always equal the autograd ones."""
    net = _perturbed(cond)
    x = torch.randn(5, N_FEATURES, dtype=torch.float64)
    for _ in range(2):
        with torch.no_grad():
            c0, t0 = net(x)
        c1, t1 = net(x)
        torch.testing.assert_close(c0, c1.detach(), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(t0, t1.detach(), rtol=1e-12, atol=1e-12)
        with torch.no_grad():
            net.blocks[0].film.weight.add_(0.5) if cond == "film" else net.blocks[0].lin.weight.add_(0.5)
            net.token_proj[2].weight.mul_(-1.0)
    fresh = _perturbed(cond)
    fresh.load_state_dict(net.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(fresh(x)[0], net(x)[0], rtol=1e-12, atol=1e-12)
