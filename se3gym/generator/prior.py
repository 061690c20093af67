"""Closed-form structured prior of the generator: the flat guess, batched.

The network does not start from nothing: its coefficient head predicts a correction to the *flat
guess* (the reference optimizer's initial guess, :func:`se3gym.solvers._poly.flat_guess`), and its
duration head a correction to the rest-to-rest duration hint (:meth:`Limits.duration_hint`).

Flat guess, in normalised time ``u = t / T``, per twist component: among the completed polynomials
``a = a_part(boundary, T) + B_h c_f`` (``B_h`` the homogeneous completion) minimise
``int_0^1 |d^(s-1) xi / du^(s-1)|^2 du`` subject to the first-order pose condition
``int_0^T xi dt = log(g0^-1 gT)``, i.e. ``sum_p a_p / (p + 1) = log(g) / T``. The minimiser is
affine in ``a_part`` and ``log(g) / T``:

    c_f = a_part @ L1 + (log(g) / T) h^T,

with constant matrices ``L1`` ((n+1) x n_f) and ``h`` (n_f,) computed once in float64 (Gram matrix of
``d^(s-1) u^p / du^(s-1)`` on [0, 1], exact rationals). It is exact for rest-to-rest pure
translations under ``W0`` (the quintic) and a fair start elsewhere.
"""
from __future__ import annotations

import math
from fractions import Fraction
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from se3gym.geometry import se3
from se3gym.trajectory import Boundary, complete_coefficients, n_free


@lru_cache(maxsize=None)
def _homogeneous(degree: int, s: int) -> np.ndarray:
    """(n+1, n_f) map from free coefficients to all coefficients at zero boundary data."""
    nf = n_free(degree, s)
    probe = torch.zeros(nf, 6, nf, dtype=torch.float64)
    probe[:, 0, :] = torch.eye(nf, dtype=torch.float64)
    eye = torch.eye(4, dtype=torch.float64)
    a = complete_coefficients(probe, Boundary(eye, eye), 1.0, s)[:, 0, :]  # (n_f, n+1)
    return a.T.numpy().copy()


def _solve_exact(A: list, B: list) -> list:
    """``A^-1 B`` by Gauss-Jordan elimination in exact rationals (A square, lists of Fractions)."""
    n, m = len(A), len(B[0])
    M = [list(A[i]) + list(B[i]) for i in range(n)]
    for col in range(n):
        piv = next(r for r in range(col, n) if M[r][col] != 0)
        M[col], M[piv] = M[piv], M[col]
        inv = 1 / M[col][col]
        M[col] = [x * inv for x in M[col]]
        for r in range(n):
            if r != col and M[r][col] != 0:
                f = M[r][col]
                M[r] = [x - f * y for x, y in zip(M[r], M[col])]
    return [row[n:n + m] for row in M]


@lru_cache(maxsize=None)
def flat_maps(degree: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """``(L1, h)`` of the module docstring, float64 numpy (computed in exact rationals: the Gram
    matrix of the monomials is Hilbert-like and loses ~1e-7 in float64 at degree 12)."""
    n1 = degree + 1
    r = s - 1
    Bh_f = _homogeneous(degree, s)
    if not np.array_equal(Bh_f, np.round(Bh_f)):
        raise RuntimeError("homogeneous completion map is expected to be integer-valued")
    Bh = [[Fraction(int(round(x))) for x in row] for row in Bh_f]  # (n+1, n_f)
    nf = len(Bh[0])
    Hm = [[Fraction(math.perm(p, r) * math.perm(q, r), p + q - 2 * r + 1) if p >= r and q >= r else Fraction(0)
           for q in range(n1)] for p in range(n1)]
    HB = [[sum(Hm[p][q] * Bh[q][j] for q in range(n1)) for j in range(nf)] for p in range(n1)]  # (n+1, n_f)
    G = [[sum(Bh[p][i] * HB[p][j] for p in range(n1)) for j in range(nf)] for i in range(nf)]
    m = [Fraction(1, p + 1) for p in range(n1)]
    k = [sum(Bh[p][j] * m[p] for p in range(n1)) for j in range(nf)]
    # columns: G^-1 HB^T (n_f x n+1) and G^-1 k (n_f x 1)
    X = _solve_exact(G, [[HB[p][i] for p in range(n1)] + [k[i]] for i in range(nf)])
    GiHBt = [row[:n1] for row in X]
    Gk = [row[n1] for row in X]
    kGk = sum(a * b for a, b in zip(k, Gk))
    h = [x / kGk for x in Gk]
    HBGik = [sum(GiHBt[j][p] * k[j] for j in range(nf)) for p in range(n1)]  # (HB G^-1 k)_p
    L1 = [[-GiHBt[j][p] + (HBGik[p] - m[p]) * h[j] for j in range(nf)] for p in range(n1)]
    return np.array([[float(x) for x in row] for row in L1]), np.array([float(x) for x in h])


@lru_cache(maxsize=64)
def _flat_tensors(degree: int, s: int, dtype: torch.dtype, device) -> tuple[Tensor, Tensor]:
    """:func:`flat_maps` as cached tensors."""
    L1, h = flat_maps(degree, s)
    return torch.as_tensor(L1, dtype=dtype, device=device), torch.as_tensor(h, dtype=dtype, device=device)


@lru_cache(maxsize=64)
def _boundary_map(degree: int, s: int, dtype: torch.dtype, device) -> Tensor:
    """(2 (s-1), n+1) map (s >= 2) ``K`` of :func:`boundary_part` (the completion of unit boundary data at
    T = 1 and zero free coefficients, one row per datum: start derivatives, then end derivatives)."""
    nb, nf = s - 1, n_free(degree, s)
    eye4 = torch.eye(4, dtype=torch.float64)
    rows = []
    for end in ("start", "end"):
        for k in range(nb):
            data = {f: torch.zeros(6, dtype=torch.float64) for f in ("xi0", "xiT", "dxi0", "dxiT")}
            data[("xi" if k == 0 else "dxi") + ("0" if end == "start" else "T")] = torch.ones(6, dtype=torch.float64)
            a = complete_coefficients(torch.zeros(6, nf, dtype=torch.float64), Boundary(eye4, eye4, **data), 1.0, s)
            rows.append(a[0])
    return torch.stack(rows).to(dtype=dtype, device=device)


def boundary_part(boundary: Boundary, T: Tensor, s: int, degree: int) -> Tensor:
    """The completed coefficients at zero free coefficients, (..., 6, n+1): completion is linear in
    the normalised boundary data ``T^k xi^(k)`` (k < s - 1, both ends), so this is one product with a
    constant map, equal to ``complete_coefficients(0, boundary, T, s)`` (tested) in a few operations."""
    if s == 1:  # no boundary twist data
        return T.new_zeros(T.shape + (6, degree + 1))
    K = _boundary_map(degree, s, T.dtype, T.device)
    Tb = T[..., None]
    cols = [Tb ** k * boundary.derivative(k, end) if k else boundary.derivative(k, end).expand(T.shape + (6,))
            for end in ("start", "end") for k in range(s - 1)]
    return torch.stack(cols, -1) @ K


def flat_free(boundary: Boundary, T: Tensor, s: int, degree: int, log_g: Tensor | None = None) -> Tensor:
    """Free coefficients ``c_f`` (..., 6, n_f) of the flat guess (normalised time, twist units).

    Args:
        boundary: batched :class:`Boundary` (batch ``...``).
        T: (...) durations [s] (differentiable).
        s: order; degree: polynomial degree.
        log_g: optional precomputed (..., 6) ``log(g0^-1 gT)``.
    """
    return flat_free_and_part(boundary, T, s, degree, log_g)[0]


def flat_free_and_part(boundary: Boundary, T: Tensor, s: int, degree: int,
                       log_g: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """:func:`flat_free` and the completed boundary part ``a_part`` (..., 6, n+1) it is built on
    (the coefficients at ``c_f = 0``): any completion is ``a_part + c_f @ homogeneous(degree, s).T``."""
    L1, h = _flat_tensors(degree, s, T.dtype, T.device)
    a_part = boundary_part(boundary, T, s, degree)  # (..., 6, n+1)
    if log_g is None:
        log_g = se3.log(boundary.relative(), check=False)
    return a_part @ L1 + (log_g / T[..., None])[..., None] * h, a_part


def homogeneous(degree: int, s: int, like: Tensor) -> Tensor:
    """(n+1, n_f) homogeneous completion map (integer entries) in ``like``'s dtype and device."""
    return _homogeneous_tensor(degree, s, like.dtype, like.device)


@lru_cache(maxsize=64)
def _homogeneous_tensor(degree: int, s: int, dtype: torch.dtype, device) -> Tensor:
    return torch.as_tensor(_homogeneous(degree, s), dtype=dtype, device=device)


def inverse_softplus(y: Tensor) -> Tensor:
    """``x`` with ``softplus(x) = y`` for y > 0 (stable for large y)."""
    return y + torch.log(-torch.expm1(-y))
