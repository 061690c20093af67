"""The rigid-motion group SE(3): exponential, logarithm, inverse, Jacobians, membership checks.

Poses ``g = [[R, d], [0, 1]]`` are (..., 4, 4); body twists ``xi = (omega, v)`` are (..., 6),
angular part first, omega in rad (per unit time for velocities), v in m. Batched, dtype/device
preserving, finite gradients at the identity.
"""
from __future__ import annotations

import torch
from torch import Tensor

from se3gym._checks import check_tensor
from se3gym.geometry import _series, so3
from se3gym.geometry.lie import _skew

DEFAULT_TOL = so3.DEFAULT_TOL


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return torch.linalg.cross(a, b, dim=-1)


_BOTTOM: dict = {}


def _assemble(R: Tensor, d: Tensor) -> Tensor:
    """[[R, d], [0, 1]] from (..., 3, 3) and (..., 3)."""
    key = (R.dtype, R.device)
    if key not in _BOTTOM:
        _BOTTOM[key] = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=R.dtype, device=R.device)
    top = torch.cat((R, d.unsqueeze(-1)), -1)
    return torch.cat((top, _BOTTOM[key].expand(top.shape[:-2] + (1, 4))), -2)


def exp_planes(wx: Tensor, wy: Tensor, wz: Tensor, vx: Tensor, vy: Tensor, vz: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`exp` on component planes (equal-shaped tensors ``S``, one per twist component):
    returns ``(R, d)``, (3, 3, *S) and (3, *S). Elementwise work on planes is several times faster
    than on (..., 3) vectors with stacks, crosses and small matmuls (the integrators' hot path)."""
    t = wx * wx + wy * wy + wz * wz
    A, B, C = (_series.horner(k, t) for k in ("sinc", "cosc", "sinc3"))
    Ax, Ay, Az = A * wx, A * wy, A * wz
    Bx, By, Bz = B * wx, B * wy, B * wz
    bxy, bxz, byz = Bx * wy, Bx * wz, By * wz
    cx, cy, cz = wy * vz - wz * vy, wz * vx - wx * vz, wx * vy - wy * vx  # w x v
    ccx, ccy, ccz = wy * cz - wz * cy, wz * cx - wx * cz, wx * cy - wy * cx  # w x (w x v)
    # R = I + A hat(w) + B hat(w)^2,  d = V(w) v = v + B w x v + C w x (w x v)
    R = torch.stack((1 - By * wy - Bz * wz, bxy - Az, bxz + Ay,
                     bxy + Az, 1 - Bx * wx - Bz * wz, byz - Ax,
                     bxz - Ay, byz + Ax, 1 - Bx * wx - By * wy), 0).unflatten(0, (3, 3))
    d = torch.stack((vx + B * cx + C * ccx, vy + B * cy + C * ccy, vz + B * cz + C * ccz), 0)
    return R, d


def assemble_planes(R: Tensor, d: Tensor) -> Tensor:
    """(*S, 4, 4) poses ``[[R, d], [0, 1]]`` from planes R (3, 3, *S) and d (3, *S)."""
    return _assemble(R.movedim((0, 1), (-2, -1)), d.movedim(0, -1))


def _exp(xi: Tensor) -> Tensor:
    R, d = exp_planes(*xi.movedim(-1, 0).contiguous().unbind(0))
    return assemble_planes(R, d)


def exp(xi: Tensor) -> Tensor:
    """Exponential map se(3) -> SE(3).

    Args:
        xi: (..., 6) body twist, angular part first: omega [rad], v [m]; finite.

    Returns:
        (..., 4, 4) pose ``[[exp(hat(omega)), V(omega) v], [0, 1]]``; dtype and device follow ``xi``.
    """
    check_tensor(xi, "xi", (6,))
    return _exp(xi)


def _log(g: Tensor) -> Tensor:
    w = so3._log(g[..., :3, :3])
    d = g[..., :3, 3]
    t = (w * w).sum(-1)
    D = _series.evaluate("jinv", t)[..., None]
    wd = _cross(w, d)
    v = d - 0.5 * wd + D * _cross(w, wd)  # V(w)^-1 d
    return torch.cat((w, v), -1)


def log(g: Tensor, *, check: bool = True) -> Tensor:
    """Logarithm SE(3) -> se(3), principal branch (``|omega| <= pi``).

    Args:
        g: (..., 4, 4) pose.
        check: also verify ``g`` is in SE(3) within ``DEFAULT_TOL`` (see :func:`check_pose`);
            shape and finiteness are always checked.

    Returns:
        (..., 6) twist ``(omega, v)`` with ``exp(log(g)) = g``.
    """
    if check:
        check_pose(g)
    else:
        check_tensor(g, "g", (4, 4))
    return _log(g)


def inverse(g: Tensor) -> Tensor:
    """Group inverse ``[[R^T, -R^T d], [0, 1]]`` of (..., 4, 4) poses (exact, no matrix inverse)."""
    check_tensor(g, "g", (4, 4), finite=False)
    Rt = g[..., :3, :3].transpose(-1, -2)
    d = -(Rt @ g[..., :3, 3:]).squeeze(-1)
    return _assemble(Rt, d)


def V(w: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3): the translation Jacobian ``V(w) = J_l^SO3(w)``, ``d = V(w) v`` in exp."""
    return so3.left_jacobian(w)


def V_inv(w: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3): ``V(w)^-1`` (for ``|w| < 2 pi``), used by :func:`log`."""
    return so3.left_jacobian_inv(w)


def left_jacobian(xi: Tensor) -> Tensor:
    """Left Jacobian of SE(3), ``J_l(xi) = sum_k ad(xi)^k/(k+1)!``, shape (..., 6) -> (..., 6, 6).

    Block form (angular first) ``[[J(w), 0], [Q(w, v), J(w)]]`` with Barfoot's ``Q``. It satisfies
    ``exp(xi + e) = exp(J_l(xi) e) exp(xi) + O(e^2)``.
    """
    check_tensor(xi, "xi", (6,))
    w, v = xi[..., :3], xi[..., 3:]
    t = (w * w).sum(-1)
    c = _series.evaluate_many(("sinc3", "cosc4", "q3"), t)[..., None, None]
    c1, c2, c3 = c[..., 0, :, :], c[..., 1, :, :], c[..., 2, :, :]
    P = _skew(w)
    Pv = _skew(v)
    PPv = P @ Pv
    PvP = Pv @ P
    PPvP = PPv @ P
    P2 = P @ P
    Q = (0.5 * Pv + c1 * (PPv + PvP + PPvP) + c2 * (P2 @ Pv + PvP @ P - 3.0 * PPvP)
         + c3 * (PPvP @ P + P @ PPvP))
    J = so3._left_jacobian(w)
    Z = torch.zeros_like(J)
    return torch.cat((torch.cat((J, Z), -1), torch.cat((Q, J), -1)), -2)


def is_pose(g: Tensor, tol: float | None = None) -> Tensor:
    """(..., 4, 4) -> (...) bool: rotation block in SO(3) and last row ``[0, 0, 0, 1]`` within ``tol``."""
    check_tensor(g, "g", (4, 4), finite=False)
    tol = DEFAULT_TOL[g.dtype] if tol is None else tol
    last = (g[..., 3, :] - g.new_tensor([0.0, 0.0, 0.0, 1.0])).abs().amax(-1)
    return so3.is_rotation(g[..., :3, :3], tol) & (last <= tol) & torch.isfinite(g[..., :3, 3]).all(-1)


def check_pose(g: Tensor, tol: float | None = None, name: str = "g") -> Tensor:
    """Raise ``ValueError`` naming the problem unless every ``g`` is in SE(3) within ``tol``.

    Checks shape (..., 4, 4), finiteness, ``max|R^T R - I| <= tol``, ``|det R - 1| <= tol`` and
    last row ``[0, 0, 0, 1]`` (``tol`` defaults to ``DEFAULT_TOL[g.dtype]``). Returns ``g``.
    """
    check_tensor(g, name, (4, 4))
    tol = DEFAULT_TOL[g.dtype] if tol is None else tol
    if g.numel() == 0:
        return g
    gd = g.detach()
    last = (gd[..., 3, :] - g.new_tensor([0.0, 0.0, 0.0, 1.0])).abs().amax()
    orth, det = so3._rotation_errors(gd[..., :3, :3])
    if float(torch.stack((last, orth.amax(), det.abs().amax())).amax()) <= tol:
        return g
    if float(last) > tol:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], max deviation {float(last):.3g}")
    so3.check_rotation(g[..., :3, :3], tol, name=f"{name}[..., :3, :3]")
    return g
