"""The pose refinement of :func:`se3gym.generator.refine.gauss_newton` as one compiled loop per problem.

The same iteration as the torch code (its module docstring): Levenberg-Marquardt on the head output
``c`` with the linearised Jacobian from every ``every``-th grid pose (Simpson), the minimum-norm
damped step in the coefficient norm, a step kept only where it lowers ``|r|_W^2``, the damping
``mu`` divided by 10 on success and multiplied by 10 on failure (clamped to [1e-15, 1e6]), and a
problem stops once ``|r|_W^2 <= tol`` or after ``max_iter`` iterations. Each problem iterates on
its own (no batch bookkeeping); the results equal the torch loop's to rounding
(``tests/generator/test_refine.py`` compares them). Float64; arguments trusted.
"""
from __future__ import annotations

import numpy as np

from se3gym.trajectory._kernels import (N_PLANES, exp_into, grid_into, left_jacobian_into, log_into, njit, solve_into,
                                        twists_into)


@njit
def _residual(X0, MV, cb, T, every, ginv, W, G, X, P, gT, r):
    """Grid poses of the iterate ``cb`` (6, n_c) into ``G`` (its node twists ``X = X0 + cb @ MV``:
    the completion is affine in c), its residual ``log(ginv G_T)`` into ``r``; returns ``|r|_W^2``."""
    nc, N2 = MV.shape
    for i in range(6):
        for k in range(N2):
            X[i, k] = X0[i, k]
        for l in range(nc):
            cil = cb[i, l]
            for k in range(N2):
                X[i, k] += cil * MV[l, k]
    grid_into(X, T, every, G, P)
    return end_residual(G, ginv, W, gT, r)


@njit
def end_residual(G, ginv, W, gT, r):
    """``r = log(ginv G_T)`` of the last grid pose of ``G``; returns ``|r|_W^2``."""
    Q = G.shape[0] - 1
    for i in range(3):
        for j in range(4):
            gT[i, j] = ginv[i, 0] * G[Q, 0, j] + ginv[i, 1] * G[Q, 1, j] + ginv[i, 2] * G[Q, 2, j] \
                + (ginv[i, 3] if j == 3 else 0.0)
    log_into(gT, r)
    e = 0.0
    for i in range(6):
        for j in range(6):
            e += r[i] * W[i, j] * r[j]
    return e


@njit
def goal_inverse(goal, z, g, ginv):
    """``ginv = exp(log(goal))^-1``: the goal re-orthonormalised (a float32 goal is a rotation only to
    float32), then inverted as ``[[R^T, -R^T d], [0, 1]]``; ``z`` (6,), ``g`` (4, 4) scratch."""
    log_into(goal, z)
    exp_into(z[0], z[1], z[2], z[3], z[4], z[5], g)
    for i in range(3):
        for j in range(3):
            ginv[i, j] = g[j, i]
    for i in range(3):
        ginv[i, 3] = -(ginv[i, 0] * g[0, 3] + ginv[i, 1] * g[1, 3] + ginv[i, 2] * g[2, 3])
    for j in range(3):
        ginv[3, j] = 0.0
    ginv[3, 3] = 1.0


@njit
def _linearize(G, r, T, wphi, S, A, Rh, Jl, rneg, scratch):
    """The linearised Jacobian ``J = A S_full`` (6, 6 n_c) of the residual ``r`` in ``c`` from the grid
    poses ``G``, in factors (:func:`se3gym.generator.refine._jacobian_planes`): ``A`` (6, 6)
    ``= J_l(-r)^-1 Ad(G_T^-1) T`` and ``S`` (6, 3 n_c) ``= [[SR], [SD]]``, the Simpson sums of
    ``phi_q R_q`` and ``phi_q hat(d_q) R_q`` (rows (part, i), columns (j, l)), with
    ``S_full = [[SR, 0], [SD, SR]]``: the columns of the angular coefficients, then the linear ones."""
    nq, nc = wphi.shape
    S[:, :] = 0.0
    for q in range(nq):
        dx, dy, dz = G[q, 0, 3], G[q, 1, 3], G[q, 2, 3]
        for j in range(3):
            rx, ry, rz = G[q, 0, j], G[q, 1, j], G[q, 2, j]
            Dx, Dy, Dz = dy * rz - dz * ry, dz * rx - dx * rz, dx * ry - dy * rx  # d x R[:, j]
            for l in range(nc):
                w = wphi[q, l]
                col = j * nc + l
                S[0, col] += w * rx
                S[1, col] += w * ry
                S[2, col] += w * rz
                S[3, col] += w * Dx
                S[4, col] += w * Dy
                S[5, col] += w * Dz
    Q = nq - 1
    for i in range(3):
        for j in range(3):
            Rh[i, j] = G[Q, j, i]
    dh0 = -(Rh[0, 0] * G[Q, 0, 3] + Rh[0, 1] * G[Q, 1, 3] + Rh[0, 2] * G[Q, 2, 3])
    dh1 = -(Rh[1, 0] * G[Q, 0, 3] + Rh[1, 1] * G[Q, 1, 3] + Rh[1, 2] * G[Q, 2, 3])
    dh2 = -(Rh[2, 0] * G[Q, 0, 3] + Rh[2, 1] * G[Q, 1, 3] + Rh[2, 2] * G[Q, 2, 3])
    A[:, :] = 0.0  # Ad(G_T^-1) T = [[Rh, 0], [hat(dh) Rh, Rh]] T
    for j in range(3):
        x, y, z = Rh[0, j], Rh[1, j], Rh[2, j]
        for i in range(3):
            A[i, j] = Rh[i, j] * T
            A[i + 3, j + 3] = Rh[i, j] * T
        A[3, j], A[4, j], A[5, j] = (dh1 * z - dh2 * y) * T, (dh2 * x - dh0 * z) * T, (dh0 * y - dh1 * x) * T
    for i in range(6):
        rneg[i] = -r[i]
    left_jacobian_into(rneg, Jl, scratch)
    solve_into(Jl, A)


@njit
def _normal(A, S, K, N):
    """``N = J J^T = A (S_full S_full^T) A^T`` (6, 6) from the factors of :func:`_linearize`;
    ``S_full S_full^T = [[SR SR^T, SR SD^T], [SD SR^T, SD SD^T + SR SR^T]]`` into ``K``."""
    n3 = S.shape[1]
    for i in range(6):
        for j in range(i + 1):
            s = 0.0
            for k in range(n3):
                s += S[i, k] * S[j, k]
            K[i, j] = s
    for i in range(3):  # the second block column [0; SR] adds SR SR^T to the lower-right block
        for j in range(i + 1):
            K[i + 3, j + 3] += K[i, j]
    for i in range(6):
        for j in range(i):
            K[j, i] = K[i, j]
    for k in range(6):  # N = A (K A^T), K A^T into N's storage first
        for j in range(6):
            s = 0.0
            for l in range(6):
                s += K[k, l] * A[j, l]
            N[k, j] = s
    for j in range(6):
        for k in range(6):
            K[k, j] = N[k, j]
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += A[i, k] * K[k, j]
            N[i, j] = s


@njit
def gauss_newton_kernel(a0, MV, c, T, goal, W, VT, every, wphi, tol, max_iter, mu0,
                        err, err0, iters, lo, hi):
    """Refine problems ``[lo, hi)`` in place: a0 (B, 6, n+1), MV (n_c, 2 N) = ``M @ VT`` (a free
    coefficient's twists at the nodes; ``a = a0 + c M``), c (B, 6, n_c) (start in, result out),
    T (B,), goal (B, 4, 4) goal poses (re-orthonormalised here, as ``exp(log(goal))``), W (B, 6, 6)
    SPD metrics, VT (n+1, 2 N) transposed node powers, wphi (N/every + 1, n_c) Simpson-weighted free
    basis; writes err (B,) final and err0 (B,) initial ``|r|_W^2`` and iters (B,) int64."""
    nc = MV.shape[0]
    nq = wphi.shape[0]
    X0 = np.empty((6, VT.shape[1]))
    G = np.empty((nq, 4, 4))
    Gn = np.empty((nq, 4, 4))
    X = np.empty((6, VT.shape[1]))
    P = np.empty((N_PLANES, VT.shape[1] // 2))
    gT = np.empty((4, 4))
    ginv = np.zeros((4, 4))
    Winv = np.empty((6, 6))
    Wc = np.empty((6, 6))
    r = np.empty(6)
    rn = np.empty(6)
    A = np.empty((6, 6))
    y = np.empty((6, 1))
    z = np.empty(6)
    cand = np.empty((6, nc))
    S = np.empty((6, 3 * nc))
    K = np.empty((6, 6))
    Aj = np.empty((6, 6))
    Rh = np.empty((3, 3))
    Jl = np.empty((6, 6))
    rneg = np.empty(6)
    scratch = np.empty((8, 3, 3))
    for b in range(lo, hi):
        cb = c[b]
        goal_inverse(goal[b], z, gT, ginv)
        for i in range(6):
            for j in range(6):
                Wc[i, j] = W[b, i, j]
                Winv[i, j] = 1.0 if i == j else 0.0
        solve_into(Wc, Winv)
        twists_into(a0[b], VT, X0)
        e = _residual(X0, MV, cb, T[b], every, ginv, W[b], G, X, P, gT, r)
        err0[b] = e
        mu = mu0
        it = 0
        while it < max_iter and e > tol:
            _linearize(G, r, T[b], wphi, S, Aj, Rh, Jl, rneg, scratch)
            _normal(Aj, S, K, A)
            for i in range(6):  # (J J^T + mu |r|_W^2 W^-1) y = r
                for j in range(6):
                    A[i, j] += mu * e * Winv[i, j]
                y[i, 0] = r[i]
            solve_into(A, y)
            for k in range(6):  # delta = -J^T y = -S_full^T (A^T y), laid out as c (component, coefficient)
                s = 0.0
                for i in range(6):
                    s += Aj[i, k] * y[i, 0]
                z[k] = s
            for j in range(3):
                for l in range(nc):
                    col = j * nc + l
                    s = 0.0
                    for p in range(6):
                        s += S[p, col] * z[p]
                    cand[j, l] = cb[j, l] - s
                    cand[j + 3, l] = cb[j + 3, l] - (S[0, col] * z[3] + S[1, col] * z[4] + S[2, col] * z[5])
            e_new = _residual(X0, MV, cand, T[b], every, ginv, W[b], Gn, X, P, gT, rn)
            if e_new < e:  # False for NaN
                cb[:, :] = cand
                e = e_new
                r[:] = rn
                G[:, :, :] = Gn
                mu *= 0.1
            else:
                mu *= 10.0
            mu = min(1e6, max(1e-15, mu))
            it += 1
        err[b] = e
        iters[b] = it
