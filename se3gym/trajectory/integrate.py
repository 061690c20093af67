"""Poses from a twist polynomial: ``g_dot = g hat(xi)``, ``g(T) = g0 prod_k exp(Omega_k)``.

Two increments on the uniform grid ``t_k = k h``, ``h = T / n_steps``:

- ``"euler"``: the paper's piecewise-constant product, ``Omega_k = h xi(t_k)`` (order 1).
- ``"magnus4"``: two Gauss points ``t_k + h (1/2 -+ sqrt(3)/6)``,
  ``Omega_k = h/2 (xi_1 + xi_2) + sqrt(3) h^2 / 12 [xi_1, xi_2]`` (order 4). The bracket sign is
  the one for the right-multiplied (body) equation ``g_dot = g hat(xi)``; the textbook
  ``[xi_2, xi_1]`` belongs to ``Y' = A Y``. ``tests/trajectory`` measures the order.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from se3gym._checks import check_tensor
from se3gym.geometry import se3
from se3gym.trajectory import _kernels

METHODS = ("magnus4", "euler")


def _check(n_steps: object, method: object) -> None:
    if not isinstance(n_steps, int) or isinstance(n_steps, bool) or n_steps < 1:
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")


@lru_cache(maxsize=64)
def _node_powers(n_coef: int, n_steps: int, method: str, dtype: torch.dtype, device) -> Tensor:
    """(m N, n+1) powers ``tau^j`` of the nodes (cached), m = 2 Gauss points per step (first points
    of all steps, then second points) for ``"magnus4"``, m = 1 (left ends) for ``"euler"``."""
    k = torch.arange(n_steps, dtype=torch.float64)
    if method == "euler":
        tau = k / n_steps
    else:
        c = math.sqrt(3.0) / 6.0
        tau = torch.cat(((k + 0.5 - c) / n_steps, (k + 0.5 + c) / n_steps))
    return (tau[:, None] ** torch.arange(n_coef, dtype=torch.float64)).to(dtype=dtype, device=device)


def _increment_components(poly, n_steps: int, method: str) -> tuple[Tensor, ...]:
    """The six component planes (n_steps, B) of :func:`increment_planes` (no stacking: what
    :func:`se3.exp_planes` takes)."""
    a = getattr(poly, "normalized", None)
    if a is not None:  # a polynomial: the twists at all nodes as one product with the node powers
        a = a.reshape(-1, 6, a.shape[-1])
        V = _node_powers(a.shape[-1], n_steps, method, a.dtype, a.device)
        X = torch.matmul(V, a.permute(1, 2, 0))  # (6, m N, B): the twists at the nodes, as planes
    else:
        tau = _node_powers(2, n_steps, method, poly.dtype, None)[:, 1]
        X = poly.twist(tau=tau).reshape(-1, tau.shape[0], 6).permute(2, 1, 0)
    h = (torch.as_tensor(poly.T, dtype=X.dtype).reshape(-1) / n_steps)
    if method == "euler":
        return tuple((h * X).unbind(0))
    (w1x, w1y, w1z, v1x, v1y, v1z), (w2x, w2y, w2z, v2x, v2y, v2z) = X[:, :n_steps].unbind(0), X[:, n_steps:].unbind(0)
    k, hh = (math.sqrt(3.0) / 12.0) * h * h, 0.5 * h
    # Omega = h/2 (xi_1 + xi_2) + k [xi_1, xi_2]; [xi_1, xi_2] = (w1 x w2, w1 x v2 - w2 x v1)
    return (torch.addcmul(hh * (w1x + w2x), k, w1y * w2z - w1z * w2y),
            torch.addcmul(hh * (w1y + w2y), k, w1z * w2x - w1x * w2z),
            torch.addcmul(hh * (w1z + w2z), k, w1x * w2y - w1y * w2x),
            torch.addcmul(hh * (v1x + v2x), k, (w1y * v2z - w1z * v2y) - (w2y * v1z - w2z * v1y)),
            torch.addcmul(hh * (v1y + v2y), k, (w1z * v2x - w1x * v2z) - (w2z * v1x - w2x * v1z)),
            torch.addcmul(hh * (v1z + v2z), k, (w1x * v2y - w1y * v2x) - (w2x * v1y - w2y * v1x)))


def increment_planes(poly, n_steps: int, method: str = "magnus4") -> Tensor:
    """:func:`increments` as component planes: (6, n_steps, B), B the flattened batch. ``poly``: a
    TwistPolynomial, or any curve with its ``twist(tau=...)``, ``T``, ``shape`` and ``dtype``."""
    return torch.stack(_increment_components(poly, n_steps, method))


def increments(poly, n_steps: int, method: str = "magnus4") -> Tensor:
    """Lie-algebra increments of a :class:`~se3gym.trajectory.TwistPolynomial`.

    Returns:
        (..., n_steps, 6) ``Omega_k`` (dimensionless rotation [rad] and displacement [m]).
    """
    _check(n_steps, method)
    return increment_planes(poly, n_steps, method).permute(2, 1, 0).reshape(poly.shape + (n_steps, 6))


def _mul(Ra: Tensor, da: Tensor, Rb: Tensor, db: Tensor) -> tuple[Tensor, Tensor]:
    """Product of poses given as planes, R (3, 3, ...) and d (3, ...) (broadcasting)."""
    R = torch.addcmul(torch.addcmul(Ra[:, :1] * Rb[:1], Ra[:, 1:2], Rb[1:2]), Ra[:, 2:3], Rb[2:3])
    d = torch.addcmul(torch.addcmul(torch.addcmul(da, Ra[:, 0], db[0]), Ra[:, 1], db[1]), Ra[:, 2], db[2])
    return R, d


def _identity_planes(shape, like: Tensor) -> tuple[Tensor, Tensor]:
    eye = torch.eye(3, dtype=like.dtype, device=like.device)
    return eye.reshape((3, 3) + (1,) * len(shape)).expand((3, 3) + tuple(shape)), like.new_zeros((3,) + tuple(shape))


_SMALL_SCAN = 8192  # steps x problems up to which the doubling scan beats the chunked one (fewer calls)


def _scan(R: Tensor, d: Tensor, start: tuple[Tensor, Tensor] | None) -> tuple[Tensor, Tensor]:
    """Inclusive prefix products ``start S_0 S_1 ... S_k`` of step planes R (3, 3, N, B),
    d (3, N, B). Large batches: the N steps in ~sqrt(N) chunks, prefixes inside all chunks at once,
    then the chunk starts, then one product (about 2 sqrt(N) sequential products instead of N).
    Small ones (per-call overhead dominates): doubling, log2(N) products over all steps."""
    N, B = R.shape[2], R.shape[3]
    if N * B <= _SMALL_SCAN:
        o = 1
        while o < N:  # after this level, entry k holds S_(k-2o+1) ... S_k
            Rn, dn = _mul(R[:, :, :-o], d[:, :-o], R[:, :, o:], d[:, o:])
            R, d = torch.cat((R[:, :, :o], Rn), 2), torch.cat((d[:, :o], dn), 1)
            o *= 2
        return (R, d) if start is None else _mul(start[0].unsqueeze(2), start[1].unsqueeze(1), R, d)
    c = max(1, math.isqrt(N))
    nC = -(-N // c)
    if nC * c > N:  # pad with identity steps
        Ri, di = _identity_planes((nC * c - N, B), R)
        R, d = torch.cat((R, Ri), 2), torch.cat((d, di), 1)
    R, d = R.unflatten(2, (nC, c)), d.unflatten(1, (nC, c))
    Rs, ds = [R[:, :, :, 0]], [d[:, :, 0]]
    for j in range(1, c):
        Rj, dj = _mul(Rs[-1], ds[-1], R[:, :, :, j], d[:, :, j])
        Rs.append(Rj)
        ds.append(dj)
    R0, d0 = _identity_planes((B,), R) if start is None else start  # where the first chunk starts
    QR, Qd = [R0.expand(3, 3, B)], [d0.expand(3, B)]
    for k in range(1, nC):  # chunk k starts where chunk k-1 ends
        Rk, dk = _mul(QR[-1], Qd[-1], Rs[-1][:, :, k - 1], ds[-1][:, k - 1])
        QR.append(Rk)
        Qd.append(dk)
    PR, Pd = torch.stack(Rs, 3), torch.stack(ds, 2)  # (3, 3, nC, c, B)
    QR, Qd = torch.stack(QR, 2), torch.stack(Qd, 1)
    R, d = _mul(QR.unsqueeze(3), Qd.unsqueeze(2), PR, Pd)
    return R.flatten(2, 3)[:, :, :N], d.flatten(1, 2)[:, :N]


def _start_planes(g0: Tensor | None, batch, B: int) -> tuple[Tensor, Tensor] | None:
    if g0 is None:
        return None
    g = g0.expand(tuple(batch) + (4, 4)).reshape(B, 4, 4)
    return g[:, :3, :3].permute(1, 2, 0), g[:, :3, 3].permute(1, 0)


def pose_planes(poly, n_steps: int, method: str = "magnus4", g0: Tensor | None = None,
                every: int = 1) -> tuple[Tensor, Tensor]:
    """:func:`poses` as planes (inner helper, arguments trusted): R (3, 3, n_steps/every+1, B) and
    d (3, n_steps/every+1, B), B the flattened batch, the first grid point the start. ``every``
    (a divisor of ``n_steps``): only every ``every``-th grid pose (the ``every`` steps between two
    of them multiplied as a tree), the last one still the end pose."""
    Om = _increment_components(poly, n_steps, method)
    B = Om[0].shape[-1]
    R, d = se3.exp_planes(*Om)
    if every > 1:  # steps (N, B) -> (every, N/every * B): the tree runs along the first axis
        if n_steps % every:
            raise ValueError(f"every={every} does not divide n_steps={n_steps}")
        nC = n_steps // every
        R, d = _tree(R.unflatten(2, (nC, every)).transpose(2, 3).flatten(3),
                     d.unflatten(1, (nC, every)).transpose(1, 2).flatten(2))
        R, d = R.unflatten(2, (nC, B)), d.unflatten(1, (nC, B))
    start = _start_planes(g0, poly.shape, B)
    R, d = _scan(R, d, start)
    R0, d0 = _identity_planes((B,), R) if start is None else start
    return torch.cat((R0.unsqueeze(2), R), 2), torch.cat((d0.unsqueeze(1), d), 1)


def _compiled_ok(poly, method: str) -> bool:
    """The compiled sweep (:mod:`._kernels`) serves this call: Magnus-4 on a CPU TwistPolynomial
    that no autograd or functorch transform sees (those keep the torch planes)."""
    a = getattr(poly, "normalized", None)
    return method == "magnus4" and a is not None and _kernels.serves(a, poly.T)


def _compiled_grid(poly, n_steps: int, every: int) -> Tensor:
    """(B, n_steps/every + 1, 4, 4) grid poses of the flattened batch by the compiled sweep, in
    float64 (the caller rounds to the polynomial's dtype)."""
    f64 = torch.float64
    a = poly.normalized.reshape(-1, 6, poly.normalized.shape[-1]).to(f64).contiguous().numpy()
    T = poly.T.reshape(-1).to(f64).contiguous().numpy()
    VT = _node_powers_T(a.shape[-1], n_steps)
    G = np.empty((a.shape[0], n_steps // every + 1, 4, 4))
    _kernels.run(_kernels.poses_kernel, a.shape[0], a, T, VT, every, G)
    return torch.from_numpy(G)


@lru_cache(maxsize=64)
def _node_powers_T(n_coef: int, n_steps: int) -> np.ndarray:
    """:func:`_node_powers` (Magnus-4, float64) transposed, (n+1, 2 N), as the kernels take it."""
    return _node_powers(n_coef, n_steps, "magnus4", torch.float64, None).T.contiguous().numpy()


def _start(poly, g0: Tensor | None) -> Tensor | None:
    if g0 is None:
        return None
    se3.check_pose(g0, name="g0")
    if g0.dtype != poly.dtype:
        raise ValueError(f"g0 must have dtype {poly.dtype}, got {g0.dtype}")
    try:
        torch.broadcast_shapes(g0.shape[:-2], poly.shape)
    except RuntimeError:
        raise ValueError(f"g0 of shape {tuple(g0.shape)} does not broadcast to the batch shape "
                         f"{tuple(poly.shape)}") from None
    return g0


def poses(poly, n_steps: int, method: str = "magnus4", g0: Tensor | None = None) -> Tensor:
    """Poses on the grid ``t_k = k T / n_steps``, k = 0..n_steps.

    Args:
        poly: TwistPolynomial with batch shape ``...``.
        n_steps: number of steps (>= 1).
        method: ``"magnus4"`` or ``"euler"``.
        g0: optional (..., 4, 4) start pose (default identity; by left invariance a problem from
            ``g0`` is the problem from I to ``g0^-1 gT``).

    Returns:
        (..., n_steps+1, 4, 4); the first entry is ``g0``.
    """
    _check(n_steps, method)
    g0 = _start(poly, g0)
    batch = poly.shape if g0 is None else torch.broadcast_shapes(poly.shape, g0.shape[:-2])
    if batch != poly.shape:  # a batch of starts for one polynomial (or the like)
        a = poly.normalized
        poly = type(poly).from_normalized(a.expand(tuple(batch) + a.shape[-2:]), poly.T.expand(batch))
    if _compiled_ok(poly, method):
        G = _compiled_grid(poly, n_steps, 1).to(poly.dtype).reshape(tuple(batch) + (n_steps + 1, 4, 4))
        return G if g0 is None else g0.unsqueeze(-3) @ G
    R, d = pose_planes(poly, n_steps, method, g0)
    return se3.assemble_planes(R, d).movedim(0, -3).reshape(tuple(batch) + (n_steps + 1, 4, 4))


def product(steps: Tensor) -> Tensor:
    """Ordered product ``steps[..., 0] @ steps[..., 1] @ ...`` of (..., N, 4, 4) as a pairwise tree."""
    check_tensor(steps, "steps", (4, 4), finite=False)
    x = steps.contiguous()
    while x.shape[-3] > 1:
        if x.shape[-3] % 2:
            head = x[..., :-1, :, :]
            y = head[..., 0::2, :, :] @ head[..., 1::2, :, :]
            x = torch.cat((y, x[..., -1:, :, :]), -3)
        else:
            x = x[..., 0::2, :, :] @ x[..., 1::2, :, :]
    return x[..., 0, :, :]


def _tree(R: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
    """Ordered product of step planes R (3, 3, N, B), d (3, N, B) as a pairwise tree: (3, 3, B), (3, B)."""
    while R.shape[2] > 1:
        odd = R.shape[2] % 2
        n = R.shape[2] - odd
        Rp, dp = _mul(R[:, :, 0:n:2], d[:, 0:n:2], R[:, :, 1::2], d[:, 1::2])
        if odd:
            Rp, dp = torch.cat((Rp, R[:, :, -1:]), 2), torch.cat((dp, d[:, -1:]), 1)
        R, d = Rp, dp
    return R[:, :, 0], d[:, 0]


def end_pose(poly, n_steps: int, method: str = "magnus4", g0: Tensor | None = None) -> Tensor:
    """Pose at ``T``: ``g0 prod_k exp(Omega_k)``, (..., 4, 4)."""
    _check(n_steps, method)
    g0 = _start(poly, g0)
    if _compiled_ok(poly, method):
        g = _compiled_grid(poly, n_steps, n_steps)[:, 1].to(poly.dtype).reshape(poly.shape + (4, 4))
        return g if g0 is None else g0 @ g
    R, d = _tree(*se3.exp_planes(*_increment_components(poly, n_steps, method)))
    g = se3.assemble_planes(R, d).reshape(poly.shape + (4, 4))
    return g if g0 is None else g0 @ g
