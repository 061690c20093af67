"""Shared helpers of the generator tests: tiny models and seeded problems."""
import torch

from se3gym.generator.data import sample_problems
from se3gym.generator.model import Generator, GeneratorConfig, features

TINY_NET = dict(width=32, depth=2, metric_dim=16, heads=2, attn_dim=16)


def problems(family="WCB", phase="MM", n=8, dtype=torch.float64, seed=0):
    return sample_problems(family, phase, n, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def tiny_model(variant="hard", seed=0, perturb=0.0, **kw):
    """A tiny generator with input statistics from all cells; ``perturb`` moves the (small-init)
    weights so that the heads are not ~zero."""
    torch.manual_seed(seed)
    model = Generator(GeneratorConfig.make(network=dict(TINY_NET), variant=variant, **kw))
    ps = [problems(f, p, 64, seed=seed + 1) for f in ("W0", "WH", "WB", "WC", "WCB") for p in ("RR", "RM", "MM")]
    f = torch.cat([features(q.boundary(), q.W) for q in ps])
    model.set_input_stats(f.float())
    if perturb:
        with torch.no_grad():
            for p in model.net.parameters():
                p.add_(perturb * torch.randn_like(p))
    return model.eval()
