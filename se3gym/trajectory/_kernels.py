"""Compiled (numba) kernels of the pose sweep, the hot path of integration and refinement.

Why a second home for these formulas (STYLE: one implementation per formula, except where torch's
per-call cost rules it out): a Magnus-4 sweep of 512 problems x 64 steps is ~150 torch operations
on (64, 512) planes at 10-25 us each, and a refinement needs several sweeps plus batch
bookkeeping. Here one compiled loop per problem computes its increments and exponentials as
planes along the steps (vectorised loops) and then the running product: on this 2-core CPU the
poses of a 512 batch take ~1.5 ms instead of ~3.9 ms and the Gauss-Newton refinement
(:mod:`se3gym.generator._refine_kernel`) to 1e-6 ~4 ms instead of ~23 ms (``se3gym bench
generator``, whose ``_torch`` rows time the torch paths in the same run). The torch code stays the
reference (autograd, other devices, ``jacobian="autograd"``, ``SE3GYM_KERNELS=torch``);
``tests/trajectory/test_kernels.py`` checks every function here against it to rounding, for both
sides of each series switch and near pi.

Conventions: float64, per problem, arguments trusted (the torch wrappers check them). Poses are
(4, 4) arrays ``[[R, d], [0, 1]]``; twists angular first. Kernels over a batch take a half-open
range ``[lo, hi)`` of problems and release the GIL, so :func:`run` splits a batch over threads.

The coefficient series and switch points are :mod:`se3gym.geometry._series`' (float64 column).
"""
from __future__ import annotations

import contextlib
import contextvars
import itertools
import math
import os
import threading

import numpy as np

import torch

from se3gym.geometry import _series, so3

try:  # numba is a dependency; without it (or with SE3GYM_KERNELS=torch) the torch paths run
    import numba

    njit = numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    AVAILABLE = False

    def njit(f):
        return f

#: The backends of the pose sweep, refinement and feature passes: the compiled kernels, or the torch
#: reference paths.
BACKENDS = ("compiled", "torch")
# The backend of the current context (thread, task): chosen with use_backend(...); its default is
# the process's, "torch" where SE3GYM_KERNELS=torch (read once, at import) and "compiled" otherwise.
_BACKEND: contextvars.ContextVar[str] = contextvars.ContextVar(
    "se3gym_kernels_backend", default="torch" if os.environ.get("SE3GYM_KERNELS", "").lower() == "torch" else "compiled")


def backend() -> str:
    """The backend calls in this context take: ``"compiled"`` (where numba is there) or ``"torch"``."""
    return _BACKEND.get() if AVAILABLE else "torch"


@contextlib.contextmanager
def use_backend(name: str):
    """Within the block (this thread or task only), calls take backend ``name`` (:data:`BACKENDS`);
    the previous choice is restored afterwards."""
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    token = _BACKEND.set(name)
    try:
        yield
    finally:
        _BACKEND.reset(token)


def enabled() -> bool:
    """The compiled kernels are used in this context (numba importable, backend ``"compiled"``)."""
    return backend() == "compiled"


def set_enabled(flag: bool) -> bool:
    """Choose the backend of the current context without a block (tests compare both); returns
    whether the kernels were on. Prefer :func:`use_backend`."""
    old = enabled()
    _BACKEND.set("compiled" if flag else "torch")
    return old


def serves(*tensors) -> bool:
    """The kernels serve a call on these tensors: they are on, and every tensor is on the CPU where
    no autograd or functorch transform sees it (those keep the torch paths)."""
    return enabled() and all(t.device.type == "cpu" and _series._plain(t) for t in tensors)


def disk_cached(*modules) -> bool | None:
    """Whether numba's disk cache already holds every compiled kernel of ``modules`` (default:
    this one), i.e. whether their first use loads rather than compiles; None where that cannot be
    told (numba missing, kernels off, or a numba whose cache layout is unknown)."""
    import sys

    if not enabled():
        return None
    mods = modules or (sys.modules[__name__],)
    try:
        paths = [d._cache._cache_file._index_path for m in mods for d in vars(m).values()
                 if isinstance(d, numba.core.registry.CPUDispatcher)]
    except AttributeError:  # numba's private cache layout changed
        return None
    return bool(paths) and all(os.path.exists(p) for p in paths)


@contextlib.contextmanager
def torch_paths():
    """Within the block, every call takes the torch paths (the reference; tests and benchmarks
    compare the two): ``use_backend("torch")``."""
    with use_backend("torch"):
        yield


def run(kernel, n: int, *args, threads: int | None = None) -> None:
    """``kernel(*args, lo, hi)`` over ``[0, n)`` on up to ``threads`` threads (default
    ``torch.get_num_threads()``), small batches inline. The batch goes in chunks that each thread
    takes as it comes free: right after a parallel torch operation torch's OpenMP workers spin on
    the other core for about a millisecond, and a fixed half for a second thread would wait on
    them (measured: a sweep after a matmul took as long as on one thread)."""
    if threads is None:
        import torch

        threads = torch.get_num_threads()
    k = max(1, min(threads, n // 32))
    if k == 1:
        kernel(*args, 0, n)
        return
    size = max(16, -(-n // (8 * k)))
    chunks = itertools.count()  # next() is atomic under the GIL
    errors: list[BaseException] = []

    def work() -> None:
        try:
            while (lo := next(chunks) * size) < n:
                kernel(*args, lo, min(n, lo + size))
        except BaseException as exc:  # re-raised in the caller's thread
            errors.append(exc)

    workers = [threading.Thread(target=work, daemon=True) for _ in range(k - 1)]
    for w in workers:
        w.start()
    work()
    for w in workers:
        w.join()
    if errors:
        raise errors[0]


def log_poses(g):
    """``se3.log(g)`` (..., 4, 4) -> (..., 6) by :func:`log_into`, in float64 and rounded to ``g``'s
    dtype, where the kernels serve the call (on, CPU, no autograd or functorch transform sees ``g``);
    None otherwise (the caller takes the torch log). Arguments trusted (finite poses)."""
    import torch

    if not serves(g):
        return None
    G = g.detach().reshape(-1, 4, 4).to(torch.float64).contiguous().numpy()
    out = np.empty((G.shape[0], 6))
    _log_kernel(G, out)
    return torch.from_numpy(out).to(g.dtype).reshape(g.shape[:-2] + (6,))


def _coeffs(kind: str) -> tuple[float, np.ndarray]:
    """(switch point, Taylor coefficients) of a series in float64."""
    import torch

    t_s, n = _series.SWITCH[kind][torch.float64]
    return float(t_s), np.array(_series.TAYLOR[kind][:n], dtype=np.float64)


_SINC_S, _SINC_C = _coeffs("sinc")
_COSC_S, _COSC_C = _coeffs("cosc")
_SINC3_S, _SINC3_C = _coeffs("sinc3")
_COSC4_S, _COSC4_C = _coeffs("cosc4")
_Q3_S, _Q3_C = _coeffs("q3")
_JINV_S, _JINV_C = _coeffs("jinv")
_LOGS_S, _LOGS_C = _coeffs("log_scale")
_LOG_PI = float(so3.LOG_PI_SWITCH[torch.float64])  # below this cos(theta) the axis comes from R + R^T
_TINY = float(np.finfo(np.float64).tiny)


@njit
def _horner(c, t):
    s = c[c.shape[0] - 1]
    for k in range(c.shape[0] - 2, -1, -1):
        s = s * t + c[k]
    return s


@njit
def sinc(t):
    """sin(x)/x at t = x^2."""
    if t < _SINC_S:
        return _horner(_SINC_C, t)
    x = math.sqrt(t)
    return math.sin(x) / x


@njit
def cosc(t):
    """(1 - cos x)/x^2 as 2 sin^2(x/2)/x^2 (no cancellation)."""
    if t < _COSC_S:
        return _horner(_COSC_C, t)
    x = math.sqrt(t)
    h = math.sin(0.5 * x) / x
    return 2.0 * h * h


@njit
def sinc3(t):
    """(x - sin x)/x^3."""
    if t < _SINC3_S:
        return _horner(_SINC3_C, t)
    x = math.sqrt(t)
    return (x - math.sin(x)) / (t * x)


@njit
def cosc4(t):
    """(x^2 + 2 cos x - 2)/(2 x^4)."""
    if t < _COSC4_S:
        return _horner(_COSC4_C, t)
    s = math.sin(0.5 * math.sqrt(t))
    return (t - 4.0 * s * s) / (2.0 * t * t)


@njit
def q3(t):
    """(2x - 3 sin x + x cos x)/(2 x^5)."""
    if t < _Q3_S:
        return _horner(_Q3_C, t)
    x = math.sqrt(t)
    return (2.0 * x - 3.0 * math.sin(x) + x * math.cos(x)) / (2.0 * t * t * x)


@njit
def jinv(t):
    """1/x^2 - cot(x/2)/(2x), finite on (0, 2 pi)."""
    if t < _JINV_S:
        return _horner(_JINV_C, t)
    x = math.sqrt(t)
    h = 0.5 * x
    return 1.0 / t - math.cos(h) / (2.0 * x * math.sin(h))


@njit
def exp_into(o0, o1, o2, o3, o4, o5, g):
    """``g[:3, :4] = exp(xi)`` for the twist ``(o0, o1, o2 | o3, o4, o5)``: rows 0-2 of the pose
    (:func:`se3gym.geometry.se3.exp_planes`)."""
    t = o0 * o0 + o1 * o1 + o2 * o2
    A, B, C = sinc(t), cosc(t), sinc3(t)
    g[0, 0] = 1.0 - B * (o1 * o1 + o2 * o2)
    g[0, 1] = B * o0 * o1 - A * o2
    g[0, 2] = B * o0 * o2 + A * o1
    g[1, 0] = B * o0 * o1 + A * o2
    g[1, 1] = 1.0 - B * (o0 * o0 + o2 * o2)
    g[1, 2] = B * o1 * o2 - A * o0
    g[2, 0] = B * o0 * o2 - A * o1
    g[2, 1] = B * o1 * o2 + A * o0
    g[2, 2] = 1.0 - B * (o0 * o0 + o1 * o1)
    cx, cy, cz = o1 * o5 - o2 * o4, o2 * o3 - o0 * o5, o0 * o4 - o1 * o3  # w x v
    # V(w) v = v + B w x v + C w x (w x v)
    g[0, 3] = o3 + B * cx + C * (o1 * cz - o2 * cy)
    g[1, 3] = o4 + B * cy + C * (o2 * cx - o0 * cz)
    g[2, 3] = o5 + B * cz + C * (o0 * cy - o1 * cx)


@njit
def log_into(g, out):
    """``out[:6] = log(g)`` (principal branch), g a (4, 4) pose: :func:`se3gym.geometry.se3.log`."""
    sx = 0.5 * (g[2, 1] - g[1, 2])
    sy = 0.5 * (g[0, 2] - g[2, 0])
    sz = 0.5 * (g[1, 0] - g[0, 1])  # sin(theta) * axis
    c = min(1.0, max(-1.0, 0.5 * (g[0, 0] + g[1, 1] + g[2, 2] - 1.0)))
    s2 = sx * sx + sy * sy + sz * sz
    if c < _LOG_PI:  # near pi the antisymmetric part loses the axis: take it from R + R^T
        d0, d1, d2 = g[0, 0] - c, g[1, 1] - c, g[2, 2] - c
        k = 0 if (d0 >= d1 and d0 >= d2) else (1 if d1 >= d2 else 2)
        dk = d0 if k == 0 else (d1 if k == 1 else d2)
        q = 1.0 / math.sqrt(max(dk * (1.0 - c), _TINY))
        ux = (0.5 * (g[0, k] + g[k, 0]) - (c if k == 0 else 0.0)) * q
        uy = (0.5 * (g[1, k] + g[k, 1]) - (c if k == 1 else 0.0)) * q
        uz = (0.5 * (g[2, k] + g[k, 2]) - (c if k == 2 else 0.0)) * q
        if ux * sx + uy * sy + uz * sz < 0.0:
            ux, uy, uz = -ux, -uy, -uz
        th = math.atan2(math.sqrt(s2), c)
        wx, wy, wz = th * ux, th * uy, th * uz
    else:
        if s2 < _LOGS_S and c > 0.0:  # theta / sin(theta) as a series in sin^2
            scale = _horner(_LOGS_C, s2)
        else:
            r = math.sqrt(s2)
            scale = math.atan2(r, c) / r
        wx, wy, wz = scale * sx, scale * sy, scale * sz
    dx, dy, dz = g[0, 3], g[1, 3], g[2, 3]
    D = jinv(wx * wx + wy * wy + wz * wz)
    ax, ay, az = wy * dz - wz * dy, wz * dx - wx * dz, wx * dy - wy * dx  # w x d
    bx, by, bz = wy * az - wz * ay, wz * ax - wx * az, wx * ay - wy * ax  # w x (w x d)
    out[0], out[1], out[2] = wx, wy, wz
    out[3] = dx - 0.5 * ax + D * bx
    out[4] = dy - 0.5 * ay + D * by
    out[5] = dz - 0.5 * az + D * bz


@njit
def _mm3(A, B, C):
    """``C = A @ B`` for (3, 3) arrays (no BLAS call, no allocation)."""
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit
def left_jacobian_into(xi, J, S):
    """``J = J_l(xi)`` (6, 6): :func:`se3gym.geometry.se3.left_jacobian` (Barfoot's Q block);
    ``S``: (8, 3, 3) scratch."""
    w0, w1, w2 = xi[0], xi[1], xi[2]
    t = w0 * w0 + w1 * w1 + w2 * w2
    B, C = cosc(t), sinc3(t)
    c1, c2, c3 = C, cosc4(t), q3(t)
    P, V, PV, VP, PVP, P2, X, Y = S[0], S[1], S[2], S[3], S[4], S[5], S[6], S[7]
    P[0, 0], P[0, 1], P[0, 2], P[1, 0], P[1, 1], P[1, 2], P[2, 0], P[2, 1], P[2, 2] = 0.0, -w2, w1, w2, 0.0, -w0, -w1, w0, 0.0
    V[0, 0], V[0, 1], V[0, 2] = 0.0, -xi[5], xi[4]
    V[1, 0], V[1, 1], V[1, 2] = xi[5], 0.0, -xi[3]
    V[2, 0], V[2, 1], V[2, 2] = -xi[4], xi[3], 0.0
    _mm3(P, V, PV)
    _mm3(V, P, VP)
    _mm3(PV, P, PVP)
    _mm3(P, P, P2)
    for i in range(3):
        for j in range(3):
            Jw = (1.0 if i == j else 0.0) + B * P[i, j] + C * P2[i, j]
            J[i, j] = Jw
            J[i, j + 3] = 0.0
            J[i + 3, j + 3] = Jw
    _mm3(P2, V, X)  # c2 term: P^2 V + V P^2 - 3 P V P
    for i in range(3):
        for j in range(3):
            J[i + 3, j] = 0.5 * V[i, j] + c1 * (PV[i, j] + VP[i, j] + PVP[i, j]) + c2 * (X[i, j] - 3.0 * PVP[i, j])
    _mm3(VP, P, X)
    _mm3(PVP, P, Y)
    for i in range(3):
        for j in range(3):
            J[i + 3, j] += c2 * X[i, j] + c3 * Y[i, j]
    _mm3(P, PVP, Y)
    for i in range(3):
        for j in range(3):
            J[i + 3, j] += c3 * Y[i, j]


@njit
def solve_into(A, B):
    """Solve ``A X = B`` in place (X in B; A is overwritten): Gaussian elimination with partial
    pivoting, for the small dense systems of the refinement (n <= 6)."""
    n, m = A.shape[0], B.shape[1]
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(A[i, k]) > abs(A[p, k]):
                p = i
        if p != k:
            for j in range(n):
                A[k, j], A[p, j] = A[p, j], A[k, j]
            for j in range(m):
                B[k, j], B[p, j] = B[p, j], B[k, j]
        inv = 1.0 / A[k, k]
        for i in range(k + 1, n):
            f = A[i, k] * inv
            if f != 0.0:
                for j in range(k + 1, n):
                    A[i, j] -= f * A[k, j]
                for j in range(m):
                    B[i, j] -= f * B[k, j]
    for k in range(n - 1, -1, -1):
        inv = 1.0 / A[k, k]
        for j in range(m):
            s = B[k, j]
            for i in range(k + 1, n):
                s -= A[k, i] * B[i, j]
            B[k, j] = s * inv


@njit
def _series_plane(c, t, out, n):
    """``out[:n] = `` the series ``c`` at ``t[:n]`` by Horner's rule, one coefficient at a time over
    the whole plane (the inner loop runs along the steps: SIMD)."""
    top = c[c.shape[0] - 1]
    for k in range(n):
        out[k] = top
    for j in range(c.shape[0] - 2, -1, -1):
        cj = c[j]
        for k in range(n):
            out[k] = out[k] * t[k] + cj


N_PLANES = 22  # rows of grid_into's step-plane scratch


@njit
def twists_into(a, VT, X):
    """``X = a @ VT``: the twists (6, 2 N) at all Gauss nodes of normalised coefficients ``a``
    (6, n+1), ``VT`` (n+1, 2 N) the transposed node powers (the first Gauss points of all steps, then
    the second ones: :func:`se3gym.trajectory.integrate._node_powers`); the inner loop runs along
    the nodes (SIMD)."""
    m, N2 = VT.shape
    for i in range(6):
        for k in range(N2):
            X[i, k] = 0.0
        for j in range(m):
            aij = a[i, j]
            for k in range(N2):
                X[i, k] += aij * VT[j, k]


@njit
def grid_into(X, T, every, G, P):
    """Magnus-4 sweep of one problem from its twists ``X`` (6, 2 N) at the Gauss nodes
    (:func:`twists_into`) and duration ``T``: writes the grid poses after every ``every``-th step
    into ``G`` (N/every + 1, 4, 4) (``G[0] = I``). ``P``: (N_PLANES, N) scratch.

    The increments and their exponentials do not depend on each other, so they are computed for
    all steps at once, each quantity a plane along the steps (loops the compiler vectorises); only
    the running product is sequential."""
    N = X.shape[1] // 2
    h = T / N
    hh = 0.5 * h
    kk = (math.sqrt(3.0) / 12.0) * h * h
    o0, o1, o2, o3, o4, o5, t = P[0], P[1], P[2], P[3], P[4], P[5], P[6]
    tmax = 0.0
    for k in range(N):
        # Omega = h/2 (xi_1 + xi_2) + sqrt(3) h^2 / 12 [xi_1, xi_2], [x, y] = (wx x wy, wx x vy - wy x vx)
        x0, x1, x2, x3, x4, x5 = X[0, k], X[1, k], X[2, k], X[3, k], X[4, k], X[5, k]
        y0, y1, y2, y3, y4, y5 = X[0, N + k], X[1, N + k], X[2, N + k], X[3, N + k], X[4, N + k], X[5, N + k]
        w0 = hh * (x0 + y0) + kk * (x1 * y2 - x2 * y1)
        w1 = hh * (x1 + y1) + kk * (x2 * y0 - x0 * y2)
        w2 = hh * (x2 + y2) + kk * (x0 * y1 - x1 * y0)
        o0[k], o1[k], o2[k] = w0, w1, w2
        o3[k] = hh * (x3 + y3) + kk * ((x1 * y5 - x2 * y4) - (y1 * x5 - y2 * x4))
        o4[k] = hh * (x4 + y4) + kk * ((x2 * y3 - x0 * y5) - (y2 * x3 - y0 * x5))
        o5[k] = hh * (x5 + y5) + kk * ((x0 * y4 - x1 * y3) - (y0 * x4 - y1 * x3))
        tk = w0 * w0 + w1 * w1 + w2 * w2
        t[k] = tk
        tmax = max(tmax, tk)
    A, B, C = P[7], P[8], P[9]
    if tmax < _SINC_S and tmax < _COSC_S and tmax < _SINC3_S:  # every step on the series side
        _series_plane(_SINC_C, t, A, N)
        _series_plane(_COSC_C, t, B, N)
        _series_plane(_SINC3_C, t, C, N)
    else:
        for k in range(N):
            A[k], B[k], C[k] = sinc(t[k]), cosc(t[k]), sinc3(t[k])
    s00, s01, s02, s10, s11, s12, s20, s21, s22 = P[10], P[11], P[12], P[13], P[14], P[15], P[16], P[17], P[18]
    e0, e1, e2 = P[19], P[20], P[21]
    for k in range(N):  # exp(Omega_k): R = I + A hat(w) + B hat(w)^2, d = v + B w x v + C w x (w x v)
        w0, w1, w2, v0, v1, v2 = o0[k], o1[k], o2[k], o3[k], o4[k], o5[k]
        Ak, Bk, Ck = A[k], B[k], C[k]
        s00[k] = 1.0 - Bk * (w1 * w1 + w2 * w2)
        s01[k] = Bk * w0 * w1 - Ak * w2
        s02[k] = Bk * w0 * w2 + Ak * w1
        s10[k] = Bk * w0 * w1 + Ak * w2
        s11[k] = 1.0 - Bk * (w0 * w0 + w2 * w2)
        s12[k] = Bk * w1 * w2 - Ak * w0
        s20[k] = Bk * w0 * w2 - Ak * w1
        s21[k] = Bk * w1 * w2 + Ak * w0
        s22[k] = 1.0 - Bk * (w0 * w0 + w1 * w1)
        cx, cy, cz = w1 * v2 - w2 * v1, w2 * v0 - w0 * v2, w0 * v1 - w1 * v0
        e0[k] = v0 + Bk * cx + Ck * (w1 * cz - w2 * cy)
        e1[k] = v1 + Bk * cy + Ck * (w2 * cx - w0 * cz)
        e2[k] = v2 + Bk * cz + Ck * (w0 * cy - w1 * cx)
    R00, R01, R02, R10, R11, R12, R20, R21, R22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    d0, d1, d2 = 0.0, 0.0, 0.0
    for i in range(4):
        for j in range(4):
            G[0, i, j] = 1.0 if i == j else 0.0
    q = 0
    left = every
    for k in range(N):  # the running product g_(k+1) = g_k exp(Omega_k)
        d0 += R00 * e0[k] + R01 * e1[k] + R02 * e2[k]
        d1 += R10 * e0[k] + R11 * e1[k] + R12 * e2[k]
        d2 += R20 * e0[k] + R21 * e1[k] + R22 * e2[k]
        a00, a01, a02 = s00[k], s01[k], s02[k]
        a10, a11, a12 = s10[k], s11[k], s12[k]
        a20, a21, a22 = s20[k], s21[k], s22[k]
        R00, R01, R02 = R00 * a00 + R01 * a10 + R02 * a20, R00 * a01 + R01 * a11 + R02 * a21, R00 * a02 + R01 * a12 + R02 * a22
        R10, R11, R12 = R10 * a00 + R11 * a10 + R12 * a20, R10 * a01 + R11 * a11 + R12 * a21, R10 * a02 + R11 * a12 + R12 * a22
        R20, R21, R22 = R20 * a00 + R21 * a10 + R22 * a20, R20 * a01 + R21 * a11 + R22 * a21, R20 * a02 + R21 * a12 + R22 * a22
        left -= 1
        if left == 0:
            left = every
            q += 1
            G[q, 0, 0], G[q, 0, 1], G[q, 0, 2], G[q, 0, 3] = R00, R01, R02, d0
            G[q, 1, 0], G[q, 1, 1], G[q, 1, 2], G[q, 1, 3] = R10, R11, R12, d1
            G[q, 2, 0], G[q, 2, 1], G[q, 2, 2], G[q, 2, 3] = R20, R21, R22, d2
            G[q, 3, 0], G[q, 3, 1], G[q, 3, 2], G[q, 3, 3] = 0.0, 0.0, 0.0, 1.0


@njit
def poses_kernel(a, T, VT, every, G, lo, hi):
    """:func:`grid_into` for problems ``[lo, hi)``: a (B, 6, n+1), T (B,), G (B, N/every+1, 4, 4)."""
    X = np.empty((6, VT.shape[1]))
    P = np.empty((N_PLANES, VT.shape[1] // 2))
    for b in range(lo, hi):
        twists_into(a[b], VT, X)
        grid_into(X, T[b], every, G[b], P)


@njit
def _log_kernel(G, out):
    """:func:`log_into` over a batch: G (B, 4, 4), out (B, 6)."""
    for b in range(G.shape[0]):
        log_into(G[b], out[b])
