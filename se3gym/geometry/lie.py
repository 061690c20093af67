"""Algebraic operators of so(3) and se(3): hat, vee, ad, Ad.

Conventions (docs/design.md): body twist ``xi = (omega, v)``, angular part first;
``hat(xi) = g^-1 g_dot``; ``ad(xi) = [[hat(w), 0], [hat(v), hat(w)]]``.
The exponential and logarithm maps live in ``so3.py`` and ``se3.py``.
"""
from __future__ import annotations

import torch
from torch import Tensor

from se3gym._checks import check_tensor


def _skew(w: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) skew matrix, no checks."""
    z = torch.zeros_like(w[..., 0])
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack(
        (
            torch.stack((z, -wz, wy), -1),
            torch.stack((wz, z, -wx), -1),
            torch.stack((-wy, wx, z), -1),
        ),
        -2,
    )


def hat(x: Tensor) -> Tensor:
    """Hat map.

    Args:
        x: (..., 3) rotation vector [rad] -> (..., 3, 3) skew matrix, or
           (..., 6) body twist (omega, v) -> (..., 4, 4) element of se(3).

    Returns:
        The matrix; dtype and device follow ``x``.
    """
    if not isinstance(x, Tensor) or x.dim() == 0 or x.shape[-1] not in (3, 6):
        raise ValueError(f"hat expects shape (..., 3) or (..., 6), got {getattr(x, 'shape', type(x))}")
    check_tensor(x, "x", (x.shape[-1],), finite=False)
    if x.shape[-1] == 3:
        return _skew(x)
    out = x.new_zeros(x.shape[:-1] + (4, 4))
    out[..., :3, :3] = _skew(x[..., :3])
    out[..., :3, 3] = x[..., 3:]
    return out


def vee(X: Tensor) -> Tensor:
    """Inverse of :func:`hat`: (..., 3, 3) -> (..., 3) or (..., 4, 4) -> (..., 6).

    The skew part is read from its antisymmetric part, so a slightly non-skew input is projected.
    """
    if not isinstance(X, Tensor) or X.dim() < 2 or tuple(X.shape[-2:]) not in ((3, 3), (4, 4)):
        raise ValueError(f"vee expects shape (..., 3, 3) or (..., 4, 4), got {getattr(X, 'shape', type(X))}")
    check_tensor(X, "X", tuple(X.shape[-2:]), finite=False)
    S = X[..., :3, :3]
    w = 0.5 * torch.stack(
        (S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]), -1
    )
    if X.shape[-1] == 3:
        return w
    return torch.cat((w, X[..., :3, 3]), -1)


def ad(xi: Tensor) -> Tensor:
    """Adjoint of se(3): (..., 6) -> (..., 6, 6), ``ad(x) y = [x, y]``.

    ``ad(xi) = [[hat(w), 0], [hat(v), hat(w)]]`` so that
    ``[x, y] = (w_x × w_y, w_x × v_y − w_y × v_x)``.
    """
    check_tensor(xi, "xi", (6,), finite=False)
    W = _skew(xi[..., :3])
    V = _skew(xi[..., 3:])
    Z = torch.zeros_like(W)
    return torch.cat((torch.cat((W, Z), -1), torch.cat((V, W), -1)), -2)


def bracket(x: Tensor, y: Tensor) -> Tensor:
    """Lie bracket ``[x, y] = ad(x) y`` of (..., 6) twists, computed with cross products."""
    wx, vx = x[..., :3], x[..., 3:]
    wy, vy = y[..., :3], y[..., 3:]
    return torch.cat(
        (torch.linalg.cross(wx, wy), torch.linalg.cross(wx, vy) - torch.linalg.cross(wy, vx)), -1
    )


def Ad(g: Tensor) -> Tensor:
    """Adjoint of SE(3): (..., 4, 4) pose -> (..., 6, 6), ``Ad(g) xi = vee(g hat(xi) g^-1)``.

    ``Ad(g) = [[R, 0], [hat(d) R, R]]`` for ``g = [[R, d], [0, 1]]``.
    """
    check_tensor(g, "g", (4, 4), finite=False)
    R = g[..., :3, :3]
    D = _skew(g[..., :3, 3]) @ R
    Z = torch.zeros_like(R)
    return torch.cat((torch.cat((R, Z), -1), torch.cat((D, R), -1)), -2)


def coad(x: Tensor, mu: Tensor) -> Tensor:
    """``ad(x)^T mu`` for (..., 6) twist ``x`` and (..., 6) covector ``mu``, with cross products.

    With ``mu = (m_w, m_v)``: ``ad(x)^T mu = (m_w × w_x + m_v × v_x, m_v × w_x)``.
    """
    wx, vx = x[..., :3], x[..., 3:]
    mw, mv = mu[..., :3], mu[..., 3:]
    return torch.cat(
        (torch.linalg.cross(mw, wx) + torch.linalg.cross(mv, vx), torch.linalg.cross(mv, wx)), -1
    )
