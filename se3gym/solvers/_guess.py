"""Initial guesses for the solvers: a decoupled rotation + world-frame translation plan.

For product metrics (W0, WH) the translational part of ``nabla^k V`` is ``R^T d^(k+1)``, so the
translation of the optimum is the Euclidean minimiser of ``int |d^(s)|^2``: the Hermite polynomial
of degree 2s-1 through the end positions and their first s-1 derivatives, whatever the rotation
does. The frame-dependent metrics WC / WCB are those metrics seen from a displaced frame; the curve
``g h``, ``h = (I, p)``, has metric ``W' = Ad_h^T W Ad_h``, block diagonal for
``hat(p) = -B^-1 D`` (B translational block, D coupling; :func:`displacement`), so the guess is
built for the point ``p``: in that frame the translation is decoupled again (exactly for WC).

The guess: rotation ``R(t) = exp(phi(t))`` with ``phi`` the Hermite polynomial from 0 to
``log R_T`` (end rates through the inverse right Jacobian), so the rotation reaches its goal; the
translation of the point p the world-frame Hermite polynomial; the body twist
``(J_r(phi) phi_dot, R^T d_dot)`` is sampled, fitted with completion in the displaced frame and
mapped back by ``Ad_h``.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from se3gym.geometry import se3, so3
from se3gym.geometry.lie import Ad, vee
from se3gym.solvers import _poly
from se3gym.trajectory import Boundary, TwistPolynomial

N_SAMPLES = 64  # fit grid of the guess


def displacement(W: Tensor) -> Tensor:
    """(6, 6) metric -> (4, 4) ``h = (I, p)``, ``hat(p) = -skew(B^-1 D)``.

    The curve ``g h`` has twist ``Ad_h^-1 xi`` and metric ``W' = Ad_h^T W Ad_h``, whose coupling
    block ``D + B hat(p)`` vanishes when ``B^-1 D`` is skew (WC, WCB)."""
    Pm = torch.linalg.solve(W[3:, 3:], W[3:, :3])
    h = torch.eye(4, dtype=W.dtype)
    h[:3, 3] = -vee(0.5 * (Pm - Pm.T))
    return h


def hermite(start: list[Tensor], end: list[Tensor]) -> Tensor:
    """Coefficients (2K, 3) in u of the degree 2K-1 polynomial with u-derivatives 0..K-1 given."""
    K = len(start)
    n = 2 * K
    rows = []
    for at in (0.0, 1.0):
        for k in range(K):
            rows.append([math.perm(j, k) * at ** (j - k) if j >= k else 0.0 for j in range(n)])
    A = torch.tensor(rows, dtype=start[0].dtype)
    return torch.linalg.solve(A, torch.stack(start + end))


def _poly_eval(c: Tensor, u: Tensor, order: int) -> Tensor:
    """(n, 3) coefficients in u -> (M, 3) ``d^order/du^order`` at ``u``."""
    n = c.shape[0]
    rows = [[math.perm(j, order) * u_k ** (j - order) if j >= order else 0.0 for j in range(n)] for u_k in u.tolist()]
    return torch.tensor(rows, dtype=c.dtype) @ c


def _simpson(f: Tensor, u: Tensor) -> Tensor:
    """Simpson's rule over the uniform grid u (odd number of points) along dim 0."""
    w = torch.ones(u.shape[0], dtype=u.dtype)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    return (w.reshape((-1,) + (1,) * (f.dim() - 1)) * f).sum(0) * (u[1] - u[0]) / 3.0


def _translation(R: Tensor, omega: Tensor, u: Tensor, g: Tensor, tw, B: Tensor, T: float, s: int) -> Tensor:
    """Body velocity v (N+1, 3) of the translation guess along the rotation R(u).

    The world-frame momentum ``mu = R B v`` (constant along WB geodesics) is a Hermite polynomial
    in u matching its end values and rates for orders <= s-2, plus ``u^(s-1) (1-u)^(s-1) c`` with
    ``c`` fixed by the displacement ``int R B^-1 R^T mu dt = d_T``; for B = m I this is exactly the
    Euclidean minimiser (the quintic for s = 3)."""
    xi0, xiT, dxi0, dxiT = tw
    R_T = g[:3, :3]
    Bv0, BvT = B @ xi0[3:], B @ xiT[3:]
    ms, me = [], []
    if s >= 2:
        ms.append(Bv0)
        me.append(R_T @ BvT)
    if s >= 3:
        ms.append(T * (torch.linalg.cross(xi0[:3], Bv0) + B @ dxi0[3:]))
        me.append(T * (R_T @ (torch.linalg.cross(xiT[:3], BvT) + B @ dxiT[3:])))
    mu = _poly_eval(hermite(ms, me), u, 0) if ms else torch.zeros(u.shape[0], 3, dtype=u.dtype)
    K = R @ torch.linalg.solve(B, R.transpose(-1, -2))  # (N+1, 3, 3) world-frame B^-1
    psi = (u * (1.0 - u)) ** (s - 1)
    rhs = g[:3, 3] - T * _simpson((K @ mu[..., None])[..., 0], u)
    c = torch.linalg.solve(T * _simpson(psi[:, None, None] * K, u), rhs)
    mu = mu + psi[:, None] * c
    return torch.linalg.solve(B, (R.transpose(-1, -2) @ mu[..., None]))[..., 0]


def decoupled_guess(b: Boundary, W: Tensor, T: float, s: int, degree: int) -> TwistPolynomial:
    """Unbatched float64 initial plan (see the module docstring)."""
    h = displacement(W)
    h_inv = se3.inverse(h)
    A_inv, A = Ad(h_inv), Ad(h)
    g = h_inv @ b.relative() @ h  # the problem of the point p, from I
    Wp = A.T @ W @ A  # its metric (block diagonal for WC, WCB)
    tw = [A_inv @ x for x in (b.xi0, b.xiT, b.dxi0, b.dxiT)]
    bp = Boundary(torch.eye(4, dtype=g.dtype), g, *tw)
    u = torch.linspace(0.0, 1.0, N_SAMPLES + 1, dtype=g.dtype)
    R_T = g[:3, :3]
    xi0, xiT, dxi0, dxiT = tw
    # rotation R(t) = exp(phi(t)): phi the Hermite polynomial from 0 to log R_T with the end rates
    # mapped by the inverse right Jacobian (omega = J_r(phi) phi_dot; the phi_ddot terms from
    # the Jacobian's own rate are left out at the end), so R(T) = R_T exactly
    phi_T = so3.log(R_T, check=False)
    Jr_inv_T = so3.left_jacobian_inv(phi_T).T
    rs, re = [torch.zeros(3, dtype=g.dtype)], [phi_T]
    if s >= 2:
        rs.append(T * xi0[:3])
        re.append(T * (Jr_inv_T @ xiT[:3]))
    if s >= 3:
        rs.append(T * T * dxi0[:3])
        re.append(T * T * (Jr_inv_T @ dxiT[:3]))
    c_phi = hermite(rs, re)
    phi, dphi = _poly_eval(c_phi, u, 0), _poly_eval(c_phi, u, 1) / T
    R = so3.exp(phi)  # (N+1, 3, 3)
    omega = (so3.left_jacobian(phi).transpose(-1, -2) @ dphi[..., None])[..., 0]
    v = _translation(R, omega, u, g, tw, Wp[3:, 3:], T, s)
    fitted = _poly.fit(u, torch.cat((omega, v), -1), bp, T, s, degree)
    return TwistPolynomial.from_normalized(A @ fitted.normalized, T)


def guess_z(b: Boundary, W: Tensor, T: float, s: int, degree: int) -> Tensor:
    """Raw free coordinates (6, n_f) of :func:`decoupled_guess` (``c_f = z P^T``)."""
    return _poly.z_from_plan(decoupled_guess(b, W, T, s, degree), s, degree)

