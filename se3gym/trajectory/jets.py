"""Exact covariant-derivative jets along a curve, Euler-Lagrange residuals, quadrature rules.

Along a curve with body twist ``xi(t)`` the covariant derivatives ``Y_k = nabla_V^k V`` obey
(docs/design.md, "The mathematics")

    Y_0 = xi,    Y_{k+1} = Y_k_dot + nabla_xi Y_k.

The connection is bilinear, ``nabla_x y = L(x) y`` with ``L(x) = sum_b x_b L(e_b)``, so time
derivatives follow the Leibniz rule. In Taylor-normalised form (``y_[m] = y^(m) / m!``) it reads

    Y_{k+1,[m]} = (m + 1) Y_{k,[m+1]} + sum_{i=0..m} L_i Y_{k,[m-i]},    L_i = L(xi_[i]).

Each level keeps the jet of ``Y_k`` up to the order the next levels need (35 matrix-vector
products per point for ``k_max = 5``). No nested autograd, no polynomial multiplication: exact
pointwise (rounding only). Differentiable (reverse mode, first order): the recursion has a
hand-written adjoint as its backward; double backward and forward-mode AD are not supported.

One implementation per formula: the connection is evaluated only by
:class:`se3gym.geometry.LeviCivita`, once per metric on the 36 basis pairs (the Christoffel table
``L(e_b)``); the curvature is assembled from that table and :func:`se3gym.geometry.bracket` as
``R(e_a, e_b) = [L_a, L_b] - L([e_a, e_b])`` (the definition ``nabla_x nabla_y - nabla_y nabla_x
- nabla_[x,y]`` on basis fields). Everything else is contraction with these tables: the
per-point matrices ``L_i`` are one GEMM per trajectory batch; the Leibniz products run as
broadcast multiply-adds over the points, which beats batched 6x6 matmuls on the CPU.

Layout: component-first stacks ``(6, J, M, B)`` (component, derivative order, point,
trajectory); the kernel runs over chunks of trajectories so each chunk stays in cache.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from se3gym.geometry.connection import LeviCivita
from se3gym.geometry.lie import bracket

K_MAX = 5  # highest covariant derivative supported (E_3 needs nabla^5 V)

# Points per chunk of the kernel: the Leibniz products of one chunk, (6, 5, points) floats per
# operand, stay in L2 cache; whole-batch tensors (512 x 64 points) run ~3x slower per element.
CHUNK_POINTS = 4096

_IA, _IB = torch.triu_indices(6, 6, 1)  # the 15 pairs a < b, row-major (R is skew in a, b)


def christoffel(W: Tensor) -> Tensor:
    """Christoffel table ``G[..., b, (a, c)] = (nabla_{e_b} e_c)_a`` of (..., 6, 6) metrics: (..., 6, 36)."""
    E = torch.eye(6, dtype=W.dtype, device=W.device)
    shape = W.shape[:-2] + (36, 6)
    x = E.repeat_interleave(6, 0).expand(shape)  # pair p = (b, c): e_b
    y = E.repeat(6, 1).expand(shape)  # e_c
    G = LeviCivita(W.unsqueeze(-3), check=False)(x, y)  # (..., 36 (b, c), 6 a)
    return G.reshape(W.shape[:-2] + (6, 6, 6)).transpose(-1, -2).reshape(W.shape[:-2] + (6, 36))


def riemann(G: Tensor) -> Tensor:
    """Curvature table from the Christoffel table (..., 6, 36): (..., 90, 6), row ``(p, c)`` holding
    ``R(e_a, e_b) e_c`` for the p-th pair ``a < b``."""
    L = G.reshape(G.shape[:-1] + (6, 6))  # L[..., b] = matrix of nabla_{e_b}
    E = torch.eye(6, dtype=G.dtype, device=G.device)
    C = bracket(E[:, None, :].expand(6, 6, 6), E[None, :, :].expand(6, 6, 6))  # [e_a, e_b] (6, 6, 6)
    La, Lb = L[..., _IA, :, :], L[..., _IB, :, :]  # (..., 15, 6, 6)
    Lab = torch.einsum("pd,...dij->...pij", C[_IA, _IB], L)
    Rm = La @ Lb - Lb @ La - Lab  # (..., 15, 6 out, 6 c)
    return Rm.transpose(-1, -2).reshape(G.shape[:-2] + (90, 6))


class Metric:
    """A batch of metrics prepared for the kernel: ``W``, Christoffel and curvature tables.

    Args:
        W: (B, 6, 6) or (1, 6, 6) SPD metrics (validated by the caller); ``B`` is the flattened
            trajectory batch, a single matrix is shared by all trajectories.
    """

    def __init__(self, W: Tensor, *, G: Tensor | None = None, R: Tensor | None = None) -> None:
        self.W = W
        self.shared = W.shape[0] == 1
        self._G, self._R = G, R

    @property
    def G(self) -> Tensor:
        """(B or 1, 6, 36) Christoffel table (built on first use)."""
        if self._G is None:
            self._G = christoffel(self.W)
        return self._G

    @property
    def R(self) -> Tensor:
        """(B or 1, 90, 6) curvature table (built on first use)."""
        if self._R is None:
            self._R = riemann(self.G)
        return self._R

    def split(self, step: int, n_chunks: int) -> list["Metric"]:
        """The metrics of ``n_chunks`` consecutive chunks of ``step`` trajectories (``torch.split``:
        one concatenation in backward instead of a zero-filled gradient per slice)."""
        n = n_chunks
        if self.shared:  # one matrix for every chunk (its own batch dim is 1, not B)
            return [self] * n
        parts = [self.W.split(step)]
        for t in (self._G, self._R):
            parts.append([None] * n if t is None else t.split(step))
        return [Metric(W, G=G, R=R) for W, G, R in zip(*parts)]

    def inner(self, y: Tensor, z: Tensor) -> Tensor:
        """``<y, z>_W`` of component-first (6, ..., B) stacks -> (..., B)."""
        Wt = self.W.permute(1, 2, 0).reshape((6, 6) + (1,) * (y.dim() - 2) + (self.W.shape[0],))
        Wz = Wt[:, 0] * z[0]
        for c in range(1, 6):
            Wz = torch.addcmul(Wz, Wt[:, c], z[c])
        return (y * Wz).sum(0)


def chunked(fn, X: Tensor, metric: Metric, *args, curvature: bool = False) -> Tensor:
    """Apply ``fn(X_chunk, metric_chunk, *args)`` over chunks of the trajectory (last) dim of X;
    ``fn`` returns tensors with the trajectory dim first. ``curvature``: ``fn`` uses ``metric.R``."""
    B = X.shape[-1]
    step = max(1, CHUNK_POINTS // max(1, X.shape[-2]))
    if B <= step:
        return fn(X, metric, *args)
    if X.shape[1] > 1:
        metric.G  # build the tables once, the chunks slice them
    if curvature:
        metric.R
    xs = X.split(step, -1)
    outs = [fn(x.contiguous(), m, *args) for x, m in zip(xs, metric.split(step, len(xs)), strict=True)]
    return torch.cat(outs, 0)


# ----------------------------------------------------------------------------- the jets

def _christoffel_rows(metric: Metric) -> Tensor:
    """(B or 1, 36, 6) Christoffel table with rows ``(c, a)``: ``L(x)[a, c] = (Gt @ x)[(c, a)]``."""
    return metric.G.reshape(-1, 6, 6, 6).permute(0, 3, 2, 1).reshape(-1, 36, 6)


def _connection_matrices(X: Tensor, Gt: Tensor, K: int) -> Tensor:
    """``L_i = nabla(xi_[i], .)`` for i < K as (6 c, 6 a, K, M, B) from the jet X (6, >=K, M, B).

    Shared metric: one GEMM, written in place. Per-trajectory metrics: six broadcast
    multiply-adds per order (a batched GEMM needs the trajectory dim first and then a transpose
    copy, 2-3x slower here).
    """
    _, _, M, B = X.shape
    if Gt.shape[0] == 1:
        return (Gt[0] @ X[:, :K].reshape(6, -1)).reshape(6, 6, K, M, B)
    Gc = Gt.permute(2, 1, 0).contiguous().unsqueeze(2)  # (6 b', 36 (c, a), 1, B)
    L = torch.empty((36, K, M, B), dtype=X.dtype, device=X.device)
    for i in range(K):
        o = L[:, i]
        torch.mul(Gc[0], X[0, i], out=o)
        for b in range(1, 6):
            o.addcmul_(Gc[b], X[b, i])
    return L.reshape(6, 6, K, M, B)


def _connection_matrices_vjp(dL: Tensor, X: Tensor, Gt: Tensor, K: int, need_G: bool):
    """Gradients of :func:`_connection_matrices` with respect to ``X[:, :K]`` and ``Gt``."""
    _, _, M, B = X.shape
    d = dL.reshape(36, K, M, B)
    if Gt.shape[0] == 1:
        dX = (Gt[0].t() @ d.reshape(36, -1)).reshape(6, K, M, B)
        dG = (d.reshape(36, -1) @ X[:, :K].reshape(6, -1).t())[None] if need_G else None
        return dX, dG
    Gc = Gt.permute(2, 1, 0).contiguous().unsqueeze(2)  # (6, 36, 1, B)
    dX = torch.stack([torch.stack([(d[:, i] * Gc[b]).sum(0) for i in range(K)]) for b in range(6)])
    dG = None
    if need_G:
        dG = torch.stack([(d * X[b, :K]).sum((1, 2)) for b in range(6)]).permute(2, 1, 0)  # (B, 36, 6)
    return dX, dG


def _scale(J: int, like: Tensor) -> Tensor:
    return torch.arange(1, J + 1, dtype=like.dtype, device=like.device).reshape((J,) + (1,) * (like.dim() - 2))


def _columns(L: Tensor, a_major: bool = False) -> list:
    """Views ``cols[i][c] = L[c, :, i]`` (or ``L[:, c, i]``) as (6, 1, M, B), made once per chunk."""
    K = L.shape[2]
    Lu = L.unsqueeze(3)  # (6, 6, K, 1, M, B)
    return [[(Lu[:, c, i] if a_major else Lu[c, :, i]) for c in range(6)] for i in range(K)]


def _level(cols: list, Y: Tensor) -> Tensor:
    """One Leibniz level (no autograd): Taylor jet (6, J+1, ...) of ``Y_k`` -> (6, J, ...) of ``Y_{k+1}``.

    ``Y_{k+1,[m]} = (m+1) Y_{k,[m+1]} + sum_i L_i Y_{k,[m-i]}``; ``cols[i][c]`` is column c of
    ``L_i``. The matrix-vector products run as six broadcast multiply-adds over the points.
    """
    J = Y.shape[1] - 1
    out = Y[:, 1:] * _scale(J, Y)
    Yc = Y[:, :J].unsqueeze(1).unbind(0)  # 6 x (1, J, ...)
    for i in range(J):
        n = J - i
        o = out[:, i:]
        for c in range(6):
            o.addcmul_(cols[i][c], Yc[c][:, :n])
    return out


class _Recursion(torch.autograd.Function):
    """``(X, Gt) -> nabla^k V, k = 0..K`` (jet X (6, K+1, M, B), Christoffel rows Gt), with the
    adjoint recursion as backward.

    Plain autograd through :func:`_level` costs ~4x the forward (a zero-filled gradient per view,
    broadcast reductions, badly strided GEMMs); the hand-written adjoint costs ~2x.
    ``tests/trajectory`` checks it against the autograd of an independent reference and by
    ``gradcheck``.
    """

    @staticmethod
    def forward(ctx, X: Tensor, Gt: Tensor) -> Tensor:
        K = X.shape[1] - 1
        L = _connection_matrices(X, Gt, K)
        cols = _columns(L)
        Ys = [X]
        for _ in range(K):
            Ys.append(_level(cols, Ys[-1]))
        ctx.save_for_backward(L, Gt, *Ys[:-1])
        return torch.stack([y[:, 0] for y in Ys], 1)

    @staticmethod
    @once_differentiable
    def backward(ctx, gv: Tensor):
        L, Gt, *Ys = ctx.saved_tensors
        K = L.shape[2]
        rows = _columns(L, a_major=True)  # rows[i][a] = row a of L_i
        dL = torch.zeros_like(L)
        G = gv[:, K:K + 1]  # gradient of the jet of Y_K (order 0 only)
        for k in reversed(range(K)):
            Y = Ys[k]
            J = Y.shape[1] - 1
            gY = torch.empty_like(Y)
            gY[:, 0] = gv[:, k]
            gY[:, 1:] = G * _scale(J, Y)
            for i in range(J):
                n = J - i
                Gi = G[:, i:]  # gradients of the orders m = i .. J-1 that used Y_[0 .. n-1]
                g = gY[:, :n]
                Gu = Gi.unsqueeze(1).unbind(0)
                for a in range(6):
                    g.addcmul_(rows[i][a], Gu[a])  # L_i^T G
                dLi = dL[:, :, i]
                for j in range(n):  # dL_i[c, a] += Y_[j]_c G_[i+j]_a
                    dLi.addcmul_(Y[:, j].unsqueeze(1), G[:, i + j].unsqueeze(0))
            G = gY
        dX, dG = _connection_matrices_vjp(dL, Ys[0], Gt, K, ctx.needs_input_grad[1])
        G[:, :K] += dX
        return G, dG


def jets(X: Tensor, metric: Metric, k_max: int) -> Tensor:
    """Covariant derivatives from the Taylor jet of the twist.

    Args:
        X: (6, K+1, M, B) Taylor-normalised twist jet ``xi^(m)/m!`` (m = 0..K, K >= k_max) at M
            points of B trajectories, component-first.
        metric: the trajectories' metrics.
        k_max: highest order wanted.

    Returns:
        (6, k_max+1, M, B): ``nabla_V^k V`` for k = 0..k_max at the points.
    """
    X = X[:, :k_max + 1]
    if k_max == 0:
        return X
    return _Recursion.apply(X.contiguous(), _christoffel_rows(metric))


@lru_cache(maxsize=8)
def _wedge_matrix(dtype: torch.dtype, device) -> Tensor:
    """(36, 15): ``(x outer y).flatten() @ P = x_a y_b - x_b y_a`` for the pairs a < b."""
    P = torch.zeros(36, 15, dtype=dtype, device=device)
    p = torch.arange(15)
    P[_IA * 6 + _IB, p] = 1.0
    P[_IB * 6 + _IA, p] = -1.0
    return P


def curvature_sum(pairs, z: Tensor, metric: Metric) -> Tensor:
    """``sum_t R(x_t, y_t) z`` by the curvature table.

    Args:
        pairs: sequence of ``(x_t, y_t)``, each (B', M, 6) at M points of B' trajectories
            (B' = B, or 1 when the metric is shared).
        z: (B', M, 6).

    Returns:
        (B', M, 6).
    """
    outer = sum(x.unsqueeze(-1) * y.unsqueeze(-2) for x, y in pairs).flatten(-2)  # (B, M, 36)
    S = outer @ _wedge_matrix(z.dtype, z.device)  # (B, M, 15): R is skew in its first two slots
    U = (S.unsqueeze(-1) * z.unsqueeze(-2)).flatten(-2)  # (B, M, 90)
    R = metric.R
    if metric.shared:
        return U @ R[0]
    return torch.bmm(U, R)


def el_from_jets(Y: Tensor, metric: Metric, s: int) -> Tensor:
    """Euler-Lagrange residual ``E_s`` from covariant derivatives.

    ``E_s = nabla^{2s-1} V + sum_{j=2..s} (-1)^j R(nabla^{2s-j-1} V, nabla^{j-2} V) V``.

    Args:
        Y: (6, K+1, M, B) ``nabla^k V`` for k = 0..K, K >= 2s-1 (component-first).
        s: order, 1, 2 or 3.

    Returns:
        (B, M, 6).
    """
    Yk = Y[:, :2 * s].permute(3, 2, 1, 0).contiguous().unbind(-2)  # 2s x (B, M, 6)
    E = Yk[2 * s - 1]
    if s >= 2:
        pairs = [((-1.0) ** j * Yk[2 * s - j - 1], Yk[j - 2]) for j in range(2, s + 1)]
        E = E + curvature_sum(pairs, Yk[0], metric)
    return E


# ----------------------------------------------------------------------------- tables

@lru_cache(maxsize=64)
def _gauss_legendre_np(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


def gauss_legendre(n: int, dtype: torch.dtype, device=None) -> tuple[Tensor, Tensor]:
    """``n``-node Gauss-Legendre rule on [0, 1]: (n,) nodes and (n,) weights (exact to degree 2n-1)."""
    x, w = _gauss_legendre_np(int(n))
    return (torch.as_tensor(x, dtype=dtype, device=device), torch.as_tensor(w, dtype=dtype, device=device))


@lru_cache(maxsize=64)
def binomial_table(n: int, K: int) -> np.ndarray:
    """(K+1, n+1) array ``C(j, k)`` (0 for j < k)."""
    return np.array([[math.comb(j, k) for j in range(n + 1)] for k in range(K + 1)], dtype=np.float64)
