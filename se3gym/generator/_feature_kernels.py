"""Compiled (numba) metric pass of the generator's inputs, for small CPU batches.

A single plan pays ~2-3 us per torch operation; the metric's validation (``metrics.check_metric``:
finiteness, symmetry, positive definiteness), its embedding (``metrics.embed``: sym, ridge,
Cholesky, the lower triangle) and the condition number of the distribution check
(``metrics.condition_number``: sym, ``eigvalsh``) are ~200 operations together. Here they are one
call per batch (:func:`metric_summary`): the same definitions (errors raised by
``metrics.metric_error``, the messages of ``check_metric``; Cholesky of ``(W + W^T)/2 + delta I``,
its lower triangle in row-major order; ``lambda_max / lambda_min`` of ``(W + W^T)/2``, ``inf``
where not positive definite), in float64, rounded to the input's dtype. The torch functions stay
the reference (autograd, other devices, ``SE3GYM_KERNELS=torch``);
``tests/generator/test_feature_kernels.py`` compares them.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from se3gym.trajectory import _kernels
from se3gym.trajectory._kernels import log_into, njit


@njit
def _sym_into(Wb, S):
    """``S = (W + W^T) / 2`` of one (6, 6) metric."""
    for i in range(6):
        for j in range(6):
            S[i, j] = 0.5 * (Wb[i, j] + Wb[j, i])


@njit
def _embed_into(S, delta, L, z):
    """``z`` (21,) = vech of the Cholesky factor ``L`` of ``S + delta I`` (row-major lower
    triangle); returns False where it is not positive definite."""
    ok = True
    for i in range(6):
        for j in range(i + 1):
            s = S[i, j] + (delta if i == j else 0.0)
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:  # also NaN
                    ok = False
                    s = 1.0
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    n = 0
    for i in range(6):
        for j in range(i + 1):
            z[n] = L[i, j]
            n += 1
    return ok


@njit
def _condition_of(S):
    """(smallest eigenvalue, lambda_max / lambda_min) of a symmetric S (inf where lambda_min <= 0)."""
    lam = np.linalg.eigvalsh(S)
    return lam[0], (lam[5] / lam[0] if lam[0] > 0.0 else np.inf)


@njit
def _embed_kernel(W, delta, out):
    """out (B, 21): the embeddings of W (B, 6, 6); returns False where one is not PD."""
    S, L = np.empty((6, 6)), np.zeros((6, 6))
    ok = True
    for b in range(W.shape[0]):
        _sym_into(W[b], S)
        ok = _embed_into(S, delta, L, out[b]) and ok
    return ok


@njit
def _condition_kernel(W, out):
    """out (B,): the condition numbers of sym(W)."""
    S = np.empty((6, 6))
    for b in range(W.shape[0]):
        _sym_into(W[b], S)
        out[b] = _condition_of(S)[1]


@njit
def _summary_kernel(W, delta, z, cond):
    """Per metric of W (B, 6, 6): the embedding into z (B, 21) and the condition number into cond
    (B,); returns (all finite, largest relative asymmetry, smallest eigenvalue of sym(W))."""
    S, L = np.empty((6, 6)), np.zeros((6, 6))
    rel_max, lam_min = 0.0, np.inf
    for b in range(W.shape[0]):
        asym, scale = 0.0, 0.0
        for i in range(6):
            for j in range(6):
                w = W[b, i, j]
                if not np.isfinite(w):
                    return False, 0.0, 0.0
                asym = max(asym, abs(w - W[b, j, i]))
                scale = max(scale, abs(w))
        rel_max = max(rel_max, asym / max(scale, 2.2250738585072014e-308))
        _sym_into(W[b], S)
        lam0, cond[b] = _condition_of(S)
        lam_min = min(lam_min, lam0)
        _embed_into(S, delta, L, z[b])  # positive definite where lam0 > 0 (else the caller raises)
    return True, rel_max, lam_min


def metric_summary(W: Tensor, delta: float, name: str = "W") -> tuple[Tensor, Tensor] | None:
    """:func:`se3gym.geometry.metrics.check_metric` (the same errors), then ``(embed(W, delta),
    condition_number(W))`` in one compiled pass where it serves, else None (the caller runs the
    torch functions). ``W``: a float tensor (..., 6, 6), checked here for that too."""
    from se3gym._checks import check_tensor
    from se3gym.geometry.metrics import metric_error

    if not (isinstance(W, Tensor) and W.dim() >= 2 and _kernels.serves(W)):
        return None
    check_tensor(W, name, (6, 6), finite=False)
    A = W.detach().reshape(-1, 6, 6).to(torch.float64).contiguous().numpy()
    z, cond = np.empty((A.shape[0], 21)), np.empty(A.shape[0])
    finite, rel, lam_min = _summary_kernel(A, float(delta), z, cond)
    if not finite:
        raise ValueError(f"{name} contains NaN or Inf")
    metric_error(name, W.dtype, rel, lam_min if A.shape[0] else None)
    batch = W.shape[:-2]
    return (torch.from_numpy(z).to(W.dtype).reshape(batch + (21,)),
            torch.from_numpy(cond).to(W.dtype).reshape(batch))


def embed(W: Tensor, delta: float) -> Tensor | None:
    """:func:`se3gym.geometry.metrics.embed` by the kernel where it serves (else None); raises the
    same ``ValueError`` where ``W + delta I`` is not positive definite."""
    if not _kernels.serves(W):
        return None
    A = W.detach().reshape(-1, 6, 6).to(torch.float64).contiguous().numpy()
    out = np.empty((A.shape[0], 21))
    if not _embed_kernel(A, float(delta), out):
        raise ValueError("W + delta I is not positive definite; cannot embed")
    return torch.from_numpy(out).to(W.dtype).reshape(W.shape[:-2] + (21,))


def condition_number(W: Tensor) -> Tensor | None:
    """:func:`se3gym.geometry.metrics.condition_number` by the kernel where it serves (else None)."""
    if not _kernels.serves(W):
        return None
    A = W.detach().reshape(-1, 6, 6).to(torch.float64).contiguous().numpy()
    out = np.empty(A.shape[0])
    _condition_kernel(A, out)
    return torch.from_numpy(out).to(W.dtype).reshape(W.shape[:-2])


@njit
def _inputs_kernel(g0, gT, xi0, xiT, dxi0, dxiT, z, cond, lo, hi, bounds, n_vec, max_cond, rate_max,
                   single, f, flags, g):
    """Per problem b: the relative pose ``g0^-1 gT`` into g (B, 4, 4), the 60 features of
    ``model.features`` into f (B, 60) (rounded to float32 first where ``single``) and the five
    distribution flags of ``plan.distribution_flags`` into flags (B, 5): relative pose, boundary
    twists, metric (features outside [lo, hi]), boundary rates (the first ``n_vec`` boundary vectors
    over ``bounds``), metric condition (``cond > max_cond``)."""
    w = np.empty(6)
    for b in range(g0.shape[0]):
        for i in range(3):
            for j in range(3):
                g[b, i, j] = g0[b, 0, i] * gT[b, 0, j] + g0[b, 1, i] * gT[b, 1, j] + g0[b, 2, i] * gT[b, 2, j]
            g[b, i, 3] = (g0[b, 0, i] * (gT[b, 0, 3] - g0[b, 0, 3]) + g0[b, 1, i] * (gT[b, 1, 3] - g0[b, 1, 3])
                          + g0[b, 2, i] * (gT[b, 2, 3] - g0[b, 2, 3]))
        g[b, 3, 0], g[b, 3, 1], g[b, 3, 2], g[b, 3, 3] = 0.0, 0.0, 0.0, 1.0
        if single:  # the pose as the torch path has it: rounded to float32
            for i in range(3):
                for j in range(4):
                    g[b, i, j] = np.float32(g[b, i, j])
        log_into(g[b], w)
        for i in range(3):
            f[b, 2 * i], f[b, 2 * i + 1], f[b, 6 + i] = g[b, i, 0], g[b, i, 1], g[b, i, 3]
        for i in range(6):
            f[b, 9 + i], f[b, 15 + i], f[b, 21 + i] = w[i], xi0[b, i], xiT[b, i]
            f[b, 27 + i], f[b, 33 + i] = dxi0[b, i], dxiT[b, i]
        for i in range(21):
            f[b, 39 + i] = z[b, i]
        out = np.zeros(3, dtype=np.bool_)
        for k in range(60):
            if single:
                f[b, k] = np.float32(f[b, k])
            if f[b, k] < lo[k] or f[b, k] > hi[k]:
                out[0 if k < 15 else (1 if k < 39 else 2)] = True
        flags[b, 0], flags[b, 1], flags[b, 2] = out[0], out[1], out[2]
        rates = False
        for v in range(n_vec):
            for part in range(2):
                s = 0.0
                for i in range(3):
                    x = f[b, 15 + 6 * v + 3 * part + i]
                    s += x * x
                if math.sqrt(s) / bounds[v, part] > rate_max:
                    rates = True
        flags[b, 3] = rates
        flags[b, 4] = cond[b] > max_cond


FLAG_NAMES = ("relative_pose", "boundary_twists", "metric", "boundary_rates", "metric_condition")


def inputs(gen, bd, W: Tensor, z: Tensor, cond: Tensor, lo: Tensor, hi: Tensor, bounds: Tensor,
           rate_max: float) -> tuple[Tensor, dict, Tensor] | None:
    """``(features, flags, g_rel)`` of a flattened batch ``bd`` (B,) in one compiled pass, or None
    where it does not serve (then ``model.features`` and ``plan.distribution_flags`` run). ``z``,
    ``cond``: :func:`metric_summary`'s (B, 21) and (B,); ``lo``, ``hi``, ``bounds``: the
    distribution check's widened feature range and boundary-vector bounds (``plan._flag_tables``)."""
    if not _kernels.serves(W, *(getattr(bd, k) for k in ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT"))):
        return None
    f64 = torch.float64
    arr = [getattr(bd, k).detach().to(f64).contiguous().numpy() for k in ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT")]
    B = arr[0].shape[0]
    f, flags, g = np.empty((B, 60)), np.empty((B, 5), dtype=np.bool_), np.empty((B, 4, 4))
    n_vec = 2 * min(max(gen.cfg.s - 1, 0), 2)
    _inputs_kernel(*arr, z.detach().to(f64).contiguous().numpy(), cond.detach().to(f64).contiguous().numpy(),
                   lo.to(f64).numpy(), hi.to(f64).numpy(), bounds.to(f64).contiguous().numpy(), n_vec,
                   float(gen.cfg.max_condition), float(rate_max), W.dtype == torch.float32, f, flags, g)
    fl = torch.from_numpy(flags)
    return (torch.from_numpy(f).to(W.dtype), dict(zip(FLAG_NAMES, fl.unbind(-1))),
            torch.from_numpy(g).to(W.dtype))
