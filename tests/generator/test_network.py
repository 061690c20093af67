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
