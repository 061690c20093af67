"""Differential flatness of the quadrotor, both ways.

1. Flat outputs -> states and inputs (``flat_to_state``): with the desired force
   ``F = m (x_ddot + g e3)`` the thrust axis is ``b3 = F/|F|``, the heading fixes
   ``b2 = b3 × b1c / |b3 × b1c|`` with ``b1c = (cos ψ, sin ψ, 0)``, ``b1 = b2 × b3`` and
   ``R = [b1 b2 b3]`` (``attitude_from_force``; the controller builds its R_d with this same
   function). Differentiating the normalisations twice with ``F_dot = m x_dddot``,
   ``F_ddot = m x_ddddot`` and ψ, ψ_dot, ψ_ddot gives ``R_dot``, ``R_ddot``, hence
   ``Ω = vee(Rᵀ R_dot)``, ``Ω_dot = vee(Rᵀ R_ddot)`` (``Ṙᵀ Ṙ`` is symmetric and drops out),
   collective thrust ``f = F · b3`` and moments ``τ = J Ω_dot + Ω × J Ω``.
   Singular where b3 is horizontal and parallel to b1c (90° pitch towards the heading) or F = 0.
2. An SE(3) trajectory -> flat reference (``reference_from_twist``): poses ``g(t) = g0 g_rel(t)``
   from the polynomial's own pose integration; with body twist ``xi = (ω, v)`` the world position
   derivatives follow ``d^(k+1) = R u_k`` with ``u_0 = v``, ``u_{k+1} = u_k_dot + ω × u_k``
   (from ``d/dt (R u) = R (u_dot + ω × u)``); the heading is that of the body x axis,
   ``ψ = atan2(b1_y, b1_x)`` with ``b1 = R e1``, ``b1_dot = R (ω × e1)``,
   ``b1_ddot = R (ω_dot × e1 + ω × (ω × e1))``.

numpy, float64, any leading dims ``...``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quad_sim._loop import kernel
from quad_sim.model import GRAVITY
from quad_sim.so3np import cross, vee

__all__ = ["FlatState", "attitude_from_force", "attitude_jet", "flat_to_state", "reference_from_twist",
           "references_from_twists"]

E3 = np.array([0.0, 0.0, 1.0])


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, -1, keepdims=True)


def _unit_jet(F, F1, F2):
    """u = F/|F| and its first two time derivatives, given those of F; (..., 3) each."""
    n = np.sqrt(_dot(F, F))
    u = F / n
    n1 = _dot(u, F1)
    u1 = (F1 - n1 * u) / n
    n2 = _dot(u1, F1) + _dot(u, F2)
    u2 = (F2 - n2 * u - 2.0 * n1 * u1) / n
    return u, u1, u2


def _heading_jet(yaw, yaw_dot, yaw_ddot):
    """b1c = (cos ψ, sin ψ, 0) and its first two derivatives; (...) in, (..., 3) each out."""
    b = _heading(yaw)
    perp = np.stack((-b[..., 1], b[..., 0], b[..., 2]), -1)
    yd, ydd = np.asarray(yaw_dot)[..., None], np.asarray(yaw_ddot)[..., None]
    return b, yd * perp, ydd * perp - yd * yd * b


def _norm(a: np.ndarray):
    """|a| over the last axis, keepdims; a float for a single vector (the per-step path)."""
    if a.ndim == 1:
        return math.sqrt(a @ a)
    return np.sqrt(_dot(a, a))


def _heading(yaw) -> np.ndarray:
    """(...) heading [rad] -> (..., 3) unit vector (cos ψ, sin ψ, 0)."""
    if isinstance(yaw, float):  # the per-step path
        return np.array((math.cos(yaw), math.sin(yaw), 0.0))
    yaw = np.asarray(yaw, dtype=float)
    b = np.zeros(yaw.shape + (3,))
    b[..., 0], b[..., 1] = np.cos(yaw), np.sin(yaw)
    return b


def attitude_from_force(F: np.ndarray, yaw) -> np.ndarray:
    """Desired attitude from a desired force and a heading.

    Args:
        F: (..., 3) desired force [N] in the world frame (thrust axis b3 = F/|F|).
        yaw: (...) heading ψ [rad]; b1 is the projection of (cos ψ, sin ψ, 0) orthogonal to b3.

    Returns:
        (..., 3, 3) rotation R = [b1 b2 b3] (columns), body to world.
    """
    b3 = F / _norm(F)
    b2 = cross(b3, _heading(yaw))
    b2 /= _norm(b2)
    return np.stack((cross(b2, b3), b2, b3), -1) if F.ndim > 1 else np.array((cross(b2, b3), b2, b3)).T


def attitude_jet(F, F1, F2, yaw, yaw_dot, yaw_ddot):
    """``attitude_from_force`` and its first two time derivatives.

    Args:
        F, F1, F2: (..., 3) desired force [N] and its derivatives [N/s], [N/s^2].
        yaw, yaw_dot, yaw_ddot: (...) heading [rad] and its derivatives [rad/s], [rad/s^2].

    Returns:
        R, R_dot, R_ddot, each (..., 3, 3).
    """
    b3, b31, b32 = _unit_jet(F, F1, F2)
    c, c1, c2 = _heading_jet(yaw, yaw_dot, yaw_ddot)
    w = cross(b3, c)
    w1 = cross(b31, c) + cross(b3, c1)
    w2 = cross(b32, c) + 2.0 * cross(b31, c1) + cross(b3, c2)
    b2, b21, b22 = _unit_jet(w, w1, w2)
    b1 = cross(b2, b3)
    b11 = cross(b21, b3) + cross(b2, b31)
    b12 = cross(b22, b3) + 2.0 * cross(b21, b31) + cross(b2, b32)
    R = np.stack((b1, b2, b3), -1)
    R1 = np.stack((b11, b21, b31), -1)
    R2 = np.stack((b12, b22, b32), -1)
    return R, R1, R2


@dataclass(frozen=True)
class FlatState:
    """States and inputs along a flat trajectory (arrays with leading dims ``...``).

    Attributes:
        R: (..., 3, 3) attitude, body to world.
        omega: (..., 3) body angular velocity Ω [rad/s].
        omega_dot: (..., 3) body angular acceleration [rad/s^2].
        thrust: (...) collective thrust f [N].
        moment: (..., 3) body moments τ = J Ω_dot + Ω × J Ω [N m].
        force: (..., 3) desired world force m (x_ddot + g e3) [N].
    """

    R: np.ndarray
    omega: np.ndarray
    omega_dot: np.ndarray
    thrust: np.ndarray
    moment: np.ndarray
    force: np.ndarray


def flat_to_state(x_ddot, x_dddot, x_ddddot, yaw, yaw_dot, yaw_ddot, mass: float, inertia) -> FlatState:
    """Flat outputs -> attitude, body rates, angular acceleration, thrust and moments.

    Args:
        x_ddot, x_dddot, x_ddddot: (..., 3) world acceleration [m/s^2], jerk [m/s^3], snap [m/s^4].
        yaw, yaw_dot, yaw_ddot: (...) heading [rad], [rad/s], [rad/s^2].
        mass: [kg]. inertia: (3,) principal moments [kg m^2] or a (3, 3) matrix.

    Returns:
        :class:`FlatState`. Position and velocity do not enter (they are flat outputs themselves).
    """
    a = np.asarray(x_ddot, dtype=float)
    J = np.asarray(inertia, dtype=float)
    J = np.diag(J) if J.shape == (3,) else J
    if _flat_kernel is not None and a.ndim == 2 and a.shape[0] >= 8:  # per sample, compiled (tested equal)
        n = a.shape[0]
        args = [np.ascontiguousarray(np.broadcast_to(np.asarray(v, dtype=float), shape)) for v, shape in (
            (a, (n, 3)), (x_dddot, (n, 3)), (x_ddddot, (n, 3)), (yaw, (n,)), (yaw_dot, (n,)), (yaw_ddot, (n,)))]
        R, W, WD, M, F = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        thrust = np.empty(n)
        _flat_kernel(*args, float(mass), GRAVITY, np.ascontiguousarray(J), R, W, WD, thrust, M, F)
        return FlatState(R=R, omega=W, omega_dot=WD, thrust=thrust, moment=M, force=F)
    F = mass * (a + GRAVITY * E3)
    R, R1, R2 = attitude_jet(F, mass * np.asarray(x_dddot, float), mass * np.asarray(x_ddddot, float),
                             np.asarray(yaw, float), np.asarray(yaw_dot, float), np.asarray(yaw_ddot, float))
    Rt = np.swapaxes(R, -1, -2)
    omega = vee(Rt @ R1)
    omega_dot = vee(Rt @ R2)
    Jw = omega @ J.T
    moment = omega_dot @ J.T + cross(omega, Jw)
    thrust = np.sum(F * R[..., :, 2], -1)
    return FlatState(R=R, omega=omega, omega_dot=omega_dot, thrust=thrust, moment=moment, force=F)


_flat_kernel = kernel("flat_state")


def _position_jets(omega_jet: list[np.ndarray], v_jet: list[np.ndarray]) -> list[np.ndarray]:
    """Body-frame u_k (k = 0..K-1) with d^(k+1) = R u_k, from the jets ω^(m), v^(m) (m = 0..K-1).

    u_0 = v, u_{k+1} = u_k_dot + ω × u_k, carried as jets by the Leibniz rule:
    u_{k+1}^(m) = u_k^(m+1) + Σ_i C(m, i) ω^(i) × u_k^(m−i).
    """
    from math import comb

    K = len(v_jet)
    jet, out = list(v_jet), [v_jet[0]]
    for k in range(1, K):
        jet = [jet[m + 1] + sum(comb(m, i) * cross(omega_jet[i], jet[m - i]) for i in range(m + 1))
               for m in range(K - k)]
        out.append(jet[0])
    return out


def reference_from_twist(poly, g0, dt: float):
    """An SE(3) trajectory (twist polynomial from pose ``g0``) -> a flat reference on a uniform grid.

    Args:
        poly: an unbatched ``se3gym.trajectory.TwistPolynomial`` (body twist xi = (ω, v) in rad/s,
            m/s; ``twist(t, order=k)`` its k-th derivative at times t [s]; ``poses(n)`` the poses
            from the identity at t_j = j T/n; ``T`` the duration [s]).
        g0: (4, 4) start pose (numpy or torch); the flown poses are g0 · g_rel(t).
        dt: grid step [s]; the grid is n = ceil(T/dt) equal steps over [0, T].

    Returns:
        ``FlatReference`` with x from the pose integration, x_dot .. x_ddddot = R u_0 .. R u_3 from the
        twist derivatives, and the heading of the body x axis (ψ, ψ_dot, ψ_ddot, unwrapped).
    """
    if tuple(poly.shape) != ():
        raise ValueError(f"poly must be a single (unbatched) trajectory, got batch shape {tuple(poly.shape)}")
    return references_from_twists(poly.reshape(1), [g0], dt)[0]


def references_from_twists(polys, g0s, dt: float, *, rotations: bool = False) -> list:
    """:func:`reference_from_twist` for a batch: ``polys`` a (B,)-batched ``TwistPolynomial``
    (durations may differ), ``g0s`` B start poses; one twist evaluation per derivative order for
    the whole batch (each trajectory on its own grid, padded to the longest). Returns B references,
    or with ``rotations`` B pairs (reference, (N, 3, 3) planned attitudes at its samples)."""
    import torch

    from quad_sim.reference import FlatReference

    if len(tuple(polys.shape)) != 1:
        raise ValueError(f"polys must be a (B,)-batched trajectory, got batch shape {tuple(polys.shape)}")
    B = polys.shape[0]
    Ts = polys.T.detach().cpu().numpy().astype(float).reshape(B)
    if len(g0s) != B:
        raise ValueError(f"need {B} start poses, got {len(g0s)}")
    G0 = []
    for g0 in g0s:
        g0 = np.asarray(g0.detach().cpu().numpy() if isinstance(g0, torch.Tensor) else g0, dtype=float)
        if g0.shape != (4, 4) or not np.all(np.isfinite(g0)):
            raise ValueError(f"g0 must be a finite (4, 4) pose, got shape {g0.shape}")
        G0.append(g0)
    if not (np.all(np.isfinite(Ts)) and np.all(Ts > 0) and dt > 0):
        raise ValueError(f"need durations T > 0 and dt > 0, got T={Ts.tolist()}, dt={dt}")
    ns = [max(1, math.ceil(T / dt - 1e-9)) for T in Ts]
    M = max(ns) + 1
    t = np.empty((B, M))
    for i, (T, n) in enumerate(zip(Ts, ns)):  # each on its own grid; the padding repeats its end
        t[i, : n + 1] = np.linspace(0.0, T, n + 1)
        t[i, n + 1 :] = T
    g = np.empty((B, M, 4, 4))
    for i, n in enumerate(ns):
        g[i, : n + 1] = G0[i] @ polys[i].poses(n).detach().cpu().numpy().astype(float)  # t_j = j T/n
        g[i, n + 1 :] = g[i, n]
    tt = torch.as_tensor(t, dtype=polys.dtype, device=polys.device)
    xi = [polys.twist(tt, order=m).detach().cpu().numpy().astype(float) for m in range(4)]  # (B, M, 6)
    w_jet, v_jet = [x[..., :3] for x in xi], [x[..., 3:] for x in xi]
    R = g[..., :3, :3]
    u = _position_jets(w_jet, v_jet)
    derivs = [np.einsum("...ij,...j->...i", R, uk) for uk in u]
    # heading of b1 = R e1 and its derivatives, b1_dot = R (ω × e1), b1_ddot = R (ω_dot × e1 + ω × (ω × e1))
    e1 = np.broadcast_to(np.array([1.0, 0.0, 0.0]), w_jet[0].shape)
    we1 = cross(w_jet[0], e1)
    b1, b1d = R[..., :, 0], np.einsum("...ij,...j->...i", R, we1)
    b1dd = np.einsum("...ij,...j->...i", R, cross(w_jet[1], e1) + cross(w_jet[0], we1))
    nrm = b1[..., 0] ** 2 + b1[..., 1] ** 2
    if np.any(nrm < 1e-12):
        raise ValueError("the body x axis points straight up or down somewhere: the heading is undefined")
    num = b1[..., 0] * b1d[..., 1] - b1[..., 1] * b1d[..., 0]
    num_dot = b1[..., 0] * b1dd[..., 1] - b1[..., 1] * b1dd[..., 0]
    nrm_dot = 2.0 * (b1[..., 0] * b1d[..., 0] + b1[..., 1] * b1d[..., 1])
    yaw = np.unwrap(np.arctan2(b1[..., 1], b1[..., 0]), axis=-1)
    yaw_dot = num / nrm
    yaw_ddot = (num_dot * nrm - num * nrm_dot) / nrm**2
    out = []
    for i, n in enumerate(ns):
        k = slice(0, n + 1)
        ref = FlatReference(t[i, k], g[i, k, :3, 3], *(d[i, k] for d in derivs), yaw[i, k], yaw_dot[i, k],
                            yaw_ddot[i, k])
        out.append((ref, g[i, k, :3, :3].copy()) if rotations else ref)
    return out
