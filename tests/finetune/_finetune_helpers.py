"""Shared helpers of the fine-tuning tests: the Crazyflie parameters, tiny generators, twist polynomials."""
import functools

import torch

from finetune.data import sample_quad_problems
from se3gym.generator.model import Generator, GeneratorConfig, features
from se3gym.trajectory import TwistPolynomial

TINY_NET = dict(width=32, depth=2, metric_dim=16, heads=2, attn_dim=16)


@functools.lru_cache(maxsize=1)
def params():
    import quad_sim

    return quad_sim.Quadrotor.crazyflie().params


def tiny_generator(path, seed=0):
    """An untrained tiny generator with input statistics from quadrotor problems, saved to ``path``."""
    torch.manual_seed(seed)
    gen = Generator(GeneratorConfig.make(network=dict(TINY_NET)))
    qp = sample_quad_problems(48, params(), seed=seed + 1, dtype=torch.float32)
    gen.set_input_stats(features(qp.boundary(), qp.W))
    gen.save(path)
    return path


def poly_from_samples(fn, T, degree=6, dtype=torch.float64):
    """A twist polynomial whose twist is ``fn(t) -> (P, 6)`` at Chebyshev nodes (least squares, normalised time)."""
    k = torch.arange(degree + 1, dtype=dtype)
    u = 0.5 - 0.5 * torch.cos(torch.pi * (k + 0.5) / (degree + 1))
    V = u[:, None] ** k[None, :]
    y = fn(u * T)  # (P, 6)
    a = torch.linalg.solve(V, y).T  # (6, n+1)
    return TwistPolynomial.from_normalized(a, torch.tensor(T, dtype=dtype))
