"""A small tanh MLP ``u -> xi(u)`` whose Taylor jets in its scalar input come out in one pass.

Each hidden value is carried as a truncated Taylor series in the input, ``h(u + e) = sum_k h_k e^k``.
Linear layers act on every coefficient; ``y = tanh(x)`` follows from ``y' = (1 - y^2) x'``:
``(k+1) y_{k+1} = sum_{j=0..k} (j+1) x_{j+1} (delta_{k-j} - (y^2)_{k-j})``. Derivatives are
``xi^(k) = k! xi_k``. This is exact (tests compare it with nested autograd) and far cheaper than
nested autograd for the 2s - 1 = 5 derivatives the Euler–Lagrange residual needs; training
backpropagates through it with ordinary autograd.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def tanh_jet(x: Tensor) -> Tensor:
    """Taylor coefficients of ``tanh`` of a series: (K, ...) -> (K, ...)."""
    K = x.shape[0]
    y = [torch.tanh(x[0])]
    y2 = [y[0] * y[0]]  # coefficients of y^2
    dx = [(j + 1) * x[j + 1] for j in range(K - 1)]  # coefficients of x'
    for k in range(K - 1):
        acc = dx[k] * (1.0 - y2[0])
        for j in range(k):
            acc = acc - dx[j] * y2[k - j]
        y.append(acc / (k + 1))
        m = k + 1  # y2_m = sum_i y_i y_(m-i), by symmetry
        half = sum(y[i] * y[m - i] for i in range((m + 1) // 2))
        y2.append(2.0 * half + (y[m // 2] * y[m // 2] if m % 2 == 0 else 0.0))
    return torch.stack(y)


class TaylorMLP(nn.Module):
    """MLP ``R -> R^6`` with tanh hidden layers, evaluated with its input Taylor jets.

    Args:
        width: hidden width.
        depth: number of hidden layers.
        dtype: parameter dtype (float32 or float64).
    """

    def __init__(self, width: int, depth: int, dtype: torch.dtype) -> None:
        super().__init__()
        dims = [1] + [width] * depth + [6]
        self.layers = nn.ModuleList(nn.Linear(a, b, dtype=dtype) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, u: Tensor, order: int) -> Tensor:
        """Derivatives of the output at inputs ``u``.

        Args:
            u: (M,) input points.
            order: highest derivative wanted.

        Returns:
            (order + 1, M, 6): ``d^k xi / du^k`` for k = 0..order.
        """
        K = order + 1
        h = torch.zeros((K,) + u.shape + (1,), dtype=u.dtype)
        h[0, :, 0] = u
        if K > 1:
            h[1, :, 0] = 1.0
        for i, layer in enumerate(self.layers):
            # bias enters the constant coefficient only
            z = h @ layer.weight.T
            z = torch.cat((z[:1] + layer.bias, z[1:]), 0)
            h = tanh_jet(z) if i < len(self.layers) - 1 else z
        fact = torch.tensor([math.factorial(k) for k in range(K)], dtype=u.dtype)
        return h * fact[:, None, None]
