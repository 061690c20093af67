"""Shared numerics of the solvers: a well-conditioned basis for the free coefficients, the flat
initial guess, and least-squares fits of sampled twists to completed polynomials.

Free basis. Coefficient completion (``se3gym.trajectory.complete``) is affine in the free
coefficients ``c_f``: ``a = a_part(boundary, T) + B c_f`` (normalised time), and the homogeneous
part ``B`` does not depend on T. Its columns ``phi_j(u) = u^j - (Hermite part)`` are nearly
collinear for high j, so the solvers use coordinates ``z`` with ``c_f = z P^T`` in which the
functions ``psi_i = sum_j P_ji phi_j`` are orthonormal for ``int_0^1 <psi_i^(s-1), psi_k^(s-1)> du``
(QR of their sampled (s-1)-th derivatives): the flat part of ``J_s`` becomes ``|z|^2``.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from se3gym.geometry import se3
from se3gym.trajectory import Boundary, TwistPolynomial, complete, complete_coefficients, n_free
from se3gym.trajectory.jets import gauss_legendre


@lru_cache(maxsize=32)
def _basis_np(degree: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """(n+1, n_f) homogeneous completion ``B`` and (n_f, n_f) orthonormalising ``P`` (float64)."""
    nf = n_free(degree, s)
    if nf < 1:
        raise ValueError(f"degree {degree} is too low for s={s}: need degree >= {2 * s - 2}")
    eye = torch.eye(nf, dtype=torch.float64)
    c_free = torch.zeros(nf, 6, nf, dtype=torch.float64)
    c_free[:, 0, :] = eye  # probe j puts a unit free coefficient j in component 0
    zero = Boundary(torch.eye(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64))
    a = complete_coefficients(c_free, zero, 1.0, s)[:, 0, :]  # (n_f, n+1)
    B = a.T.contiguous()
    nodes, weights = gauss_legendre(degree + 1, torch.float64)
    a6 = torch.zeros(nf, 6, degree + 1, dtype=torch.float64)
    a6[:, 0, :] = a
    vals = TwistPolynomial.from_normalized(a6, 1.0).twist(tau=nodes, order=s - 1)[..., 0]  # (n_f, Q)
    _, R = torch.linalg.qr(vals.T * weights.sqrt()[:, None])
    R = torch.sign(torch.diagonal(R))[:, None] * R  # rows: positive diagonal (deterministic sign)
    P = torch.linalg.inv(R)
    return B.numpy(), P.numpy()


def basis(degree: int, s: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """``(B, P)`` of the module docstring as tensors of ``dtype``."""
    B, P = _basis_np(degree, s)
    return torch.as_tensor(B, dtype=dtype), torch.as_tensor(P, dtype=dtype)


def plan_from_z(z: Tensor, boundary: Boundary, T: Tensor | float, s: int, P: Tensor) -> TwistPolynomial:
    """Completed polynomial from orthonormal coordinates ``z`` (..., 6, n_f)."""
    return complete(z @ P.T, boundary, T, s)


def _psi_values(P: Tensor, B: Tensor, tau: Tensor, order: int) -> Tensor:
    """(n_f, M): ``d^order psi_i / du^order`` at normalised points ``tau``."""
    nf, n1 = P.shape[0], B.shape[0]
    a6 = torch.zeros(nf, 6, n1, dtype=P.dtype)
    a6[:, 0, :] = (B @ P).T
    return TwistPolynomial.from_normalized(a6, 1.0).twist(tau=tau, order=order)[..., 0]


def flat_guess(boundary: Boundary, T: float, s: int, degree: int) -> Tensor:
    """Orthonormal coordinates ``z`` (6, n_f) of the flat initial guess.

    Minimises ``int_0^1 |xi^(s-1)(u)|^2 du`` (Euclidean, normalised time) over the completed
    polynomials subject to ``int_0^T xi dt = log(g0^-1 gT)`` (the first-order pose condition),
    which is exact for W0 rest-to-rest pure translations and a fair start elsewhere.

    Args:
        boundary: unbatched boundary data (float64).
        T: duration [s].
        s: order.
        degree: polynomial degree.
    """
    dtype = boundary.dtype
    B, P = basis(degree, s, dtype)
    nodes, weights = gauss_legendre(degree + 1, dtype)
    part = complete(torch.zeros(6, B.shape[1], dtype=dtype), boundary, T, s)
    d_part = part.twist(tau=nodes, order=s - 1) * T ** (s - 1)  # (Q, 6) u-derivatives
    d_psi = _psi_values(P, B, nodes, s - 1)  # (n_f, Q)
    r = (d_part.T * weights) @ d_psi.T  # (6, n_f): <xi_part^(s-1), psi_i^(s-1)>
    k = (_psi_values(P, B, nodes, 0) * weights).sum(-1)  # (n_f,): int psi_i du
    p = (part.twist(tau=nodes) * weights[:, None]).sum(0)  # (6,): int xi_part du
    ell = se3.log(boundary.relative(), check=False)
    gap = ell / T - p + r @ k  # constraint z k = ell/T - p written for z = -r + lam k
    return -r + gap[:, None] * k[None, :] / (k @ k)


def fit(tau: Tensor, xi: Tensor, boundary: Boundary, T: float, s: int, degree: int) -> TwistPolynomial:
    """Least-squares completed polynomial through sampled twists (boundary twist data exact).

    Args:
        tau: (M,) normalised sample times in [0, 1].
        xi: (M, 6) twists there [rad/s, m/s].
        boundary: unbatched boundary data.
        T: duration [s].
        s, degree: order and polynomial degree.

    Returns:
        Unbatched :class:`TwistPolynomial`.
    """
    dtype = xi.dtype
    B, P = basis(degree, s, dtype)
    part = complete(torch.zeros(6, B.shape[1], dtype=dtype), boundary, T, s)
    resid = xi - part.twist(tau=tau)  # (M, 6)
    A = _psi_values(P, B, tau, 0).T  # (M, n_f)
    z = torch.linalg.lstsq(A, resid).solution.T  # (6, n_f)
    return plan_from_z(z, boundary, T, s, P)


def z_from_plan(plan: TwistPolynomial, s: int, degree: int) -> Tensor:
    """Orthonormal coordinates of the free part of ``plan`` (zero-padded to ``degree``)."""
    a = plan.normalized
    if plan.degree > degree:
        raise ValueError(f"warm start has degree {plan.degree} > degree={degree}")
    c_free = a[..., 2 * (s - 1):]
    pad = degree - plan.degree
    if pad:
        c_free = torch.cat((c_free, c_free.new_zeros(c_free.shape[:-1] + (pad,))), -1)
    _, P = basis(degree, s, a.dtype)
    return torch.linalg.solve(P, c_free.transpose(-1, -2)).transpose(-1, -2)  # c_f = z P^T


def default_degree(s: int) -> int:
    """Default polynomial degree of the solvers' plans: 12 (the paper's) for s = 3, 10 below."""
    return 12 if s == 3 else 10

