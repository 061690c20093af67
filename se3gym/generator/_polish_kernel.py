"""The energy polish of :func:`se3gym.generator.polish.polish_energy` as one compiled loop per problem.

The same iteration as the torch code (its module docstring), one problem at a time: the energy
residuals ``R_q = sqrt(T w_q) L^T nabla^{s-1} V(u_q)`` and their exact Jacobian from the
connection's bilinear form at the Gauss-Legendre nodes (:func:`se3gym.generator.polish.residual_jacobian`),
the dynamic-limit excess (:class:`~se3gym.generator.polish.DynPenalty`, only its active rows enter
the normal equations), the pose residual by the Magnus-4 sweep and its linearised Jacobian
(:mod:`se3gym.generator._refine_kernel`'s factors), with a free duration the ``log T`` column by
central differences through the Laurent form of the completion (``a0(T) = sum_p T^p A_p``) and the
time residual ``sqrt(alpha_t T)``; the damped KKT step, the second-order correction, the exact-penalty
merit, the best iterate near the pose constraint and the stopping rule as there. After a rejected
step the iterate is unchanged, so its linearisation is kept and only the damping changes (the torch
loop recomputes the same numbers). The normal matrix ``J^T J`` is summed in the transposed layout
with reassociated (SIMD) sums and the KKT system solved by its Schur complement on a Cholesky
factor (Gaussian elimination of the whole system where the factor fails), both without BLAS: an
OpenBLAS call from here waits on torch's OpenMP workers, which spin on the other core for about a
millisecond after every parallel torch operation (measured: a polish phase 5x slower right after a
matmul).

Why a second home for the formulas (STYLE: one implementation per formula, except where torch's
per-call cost rules it out): one polish iteration is ~60 torch operations, ~7 ms for one problem
whatever the batch, and the cheap mode runs up to 20 of them; here an iteration of one problem takes
a fraction of a millisecond. The torch code stays the reference (autograd, other devices,
``SE3GYM_KERNELS=torch``); ``tests/generator/test_polish_kernel.py`` compares the two. Float64;
arguments trusted (the torch wrapper prepares them).
"""
from __future__ import annotations

import math

import numpy as np

from se3gym.generator._refine_kernel import _linearize, end_residual, goal_inverse
from se3gym.trajectory._kernels import N_PLANES, grid_into, njit, solve_into, twists_into

try:  # sums may be reassociated (SIMD): 2-3x faster reductions, rounding-level differences only
    import numba

    njit_sum = numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"}, error_model="numpy")
except ImportError:  # pragma: no cover - exercised only where numba is missing
    njit_sum = njit


@njit_sum
def _coefficients(A, powers, T, c, M, a):
    """``a = sum_p T^powers[p] A[p] + c @ M`` (6, n+1): the completed plan at duration T."""
    n1 = a.shape[1]
    nc = M.shape[0]
    for i in range(6):
        for j in range(n1):
            a[i, j] = 0.0
    for p in range(A.shape[0]):
        tp = T ** powers[p]
        for i in range(6):
            for j in range(n1):
                a[i, j] += tp * A[p, i, j]
    for i in range(6):
        for l in range(nc):
            cil = c[i, l]
            for j in range(n1):
                a[i, j] += cil * M[l, j]


@njit_sum
def _nab_planes(gamma, X, Y, out, xy):
    """``out[i, q] = Gamma_ijk X[j, q] Y[k, q]`` (``nabla_X Y`` at every node; planes (6, Q), the
    node axis last so the loops run along it); zero Christoffel symbols are skipped."""
    Q = X.shape[1]
    for i in range(6):
        for q in range(Q):
            out[i, q] = 0.0
    for j in range(6):
        for k in range(6):
            for q in range(Q):
                xy[q] = X[j, q] * Y[k, q]
            for i in range(6):
                g = gamma[i, j, k]
                if g != 0.0:
                    for q in range(Q):
                        out[i, q] += g * xy[q]


@njit_sum
def _node_twists(a, T, PkT, s, V):
    """``V[k, :, q] = d^k V / dt^k`` (s, 6, Q) at the nodes: ``PkT`` (s, n+1, Q) the node powers'
    k-th derivatives in the normalised time."""
    n1, Q = PkT.shape[1], PkT.shape[2]
    for k in range(s):
        inv = 1.0 / T ** k
        for i in range(6):
            for q in range(Q):
                V[k, i, q] = 0.0
            for j in range(n1):
                aij = a[i, j] * inv
                for q in range(Q):
                    V[k, i, q] += aij * PkT[k, j, q]


@njit_sum
def _energy_residuals(a, T, L, gamma, PkT, sw, s, V, R, D):
    """Energy residuals into ``R[:6 Q]`` (rows (component, node)); returns their squared sum.
    ``V`` (s, 6, Q) receives the node twists; ``D`` (5, 6, Q) scratch planes (row 4: a product plane)."""
    Q = PkT.shape[2]
    _node_twists(a, T, PkT, s, V)
    xy = D[4, 0]
    Dn = D[0]
    if s == 1:
        Dn[:, :] = V[0]
    else:
        D1 = D[1]
        _nab_planes(gamma, V[0], V[0], D1, xy)  # D1 = V' + nabla_V V
        for i in range(6):
            for q in range(Q):
                D1[i, q] += V[1, i, q]
        if s == 2:
            Dn[:, :] = D1
        else:  # D = V'' + nabla_V' V + nabla_V (V' + D1)
            u, w = D[2], D[3]
            _nab_planes(gamma, V[1], V[0], u, xy)
            for i in range(6):
                for q in range(Q):
                    w[i, q] = V[1, i, q] + D1[i, q]
            _nab_planes(gamma, V[0], w, Dn, xy)
            for i in range(6):
                for q in range(Q):
                    Dn[i, q] += V[2, i, q] + u[i, q]
    sq = math.sqrt(T)
    tot = 0.0
    for o in range(6):
        for q in range(Q):
            acc = 0.0
            for i in range(6):
                acc += L[i, o] * Dn[i, q]
            v = acc * sw[q] * sq
            R[o * Q + q] = v
            tot += v * v
    return tot


@njit_sum
def _dyn_residuals(a, T, Pd, bounds, wsc, R, off):
    """Limit-excess residuals into ``R[off:]`` (rows (order, point, part)); returns their squared sum."""
    nord, Mp, n1 = Pd.shape
    tot = 0.0
    for o in range(nord):
        inv = 1.0 / T ** o
        for k in range(Mp):
            for part in range(2):
                nrm = 0.0
                for i in range(3 * part, 3 * part + 3):
                    acc = 0.0
                    for j in range(n1):
                        acc += Pd[o, k, j] * a[i, j]
                    acc *= inv
                    nrm += acc * acc
                r = math.sqrt(nrm) / bounds[o, part] - 1.0
                v = wsc * r if r > 0.0 else 0.0
                R[off + (o * Mp + k) * 2 + part] = v
                tot += v * v
    return tot


@njit
def _pose(a, T, VT, ginv, W, X, P, G, gT, r):
    """Pose residual ``log(ginv g_T)`` of coefficients ``a`` into ``r`` (grid poses into ``G``);
    returns ``max(|r|_W^2, 0)``."""
    twists_into(a, VT, X)
    grid_into(X, T, 1, G, P)
    return max(end_residual(G, ginv, W, gT, r), 0.0)


@njit
def _objective(A, powers, T, c, M, a, L, gamma, PkT, sw, s, V, R, tmp, with_dyn, Pd, bounds, wsc, ne, free, alpha_t):
    """The polish's objective at ``(c, T)``: ``a`` the completed plan, the energy residuals (and the
    limit excess with ``with_dyn``) into ``R``, node twists into ``V``; plus ``alpha_t T`` when T is free."""
    _coefficients(A, powers, T, c, M, a)
    J = _energy_residuals(a, T, L, gamma, PkT, sw, s, V, R, tmp)
    if with_dyn:
        J += _dyn_residuals(a, T, Pd, bounds, wsc, R, ne)
    if free:
        J += alpha_t * T
    return J


@njit_sum
def _g_h_planes(gamma, X, Gp, Hp):
    """``Gp = G(X)``, ``G(x)_ik = Gamma_ijk x_j`` (``nabla_x .``), and ``Hp = H(X)``,
    ``H(x)_ij = Gamma_ijk x_k`` (``nabla_. x``), as (6, 6, Q) planes of the nodes' X (6, Q)."""
    Q = X.shape[1]
    for i in range(6):
        for j in range(6):
            for q in range(Q):
                Gp[i, j, q] = 0.0
                Hp[i, j, q] = 0.0
    for i in range(6):
        for j in range(6):
            for k in range(6):
                g = gamma[i, j, k]
                if g != 0.0:
                    for q in range(Q):
                        Gp[i, k, q] += g * X[j, q]
                        Hp[i, j, q] += g * X[k, q]


@njit_sum
def _energy_jacobian(V, T, L, gamma, PMkT, sw, s, Jt, C, B, Gp, Hp, D):
    """The energy rows' Jacobian in ``c``, transposed, into ``Jt[:6 n_c]`` (rows (component,
    coefficient), columns (component, node)) from the node twists ``V`` (s, 6, Q) of
    :func:`_energy_residuals` (:func:`se3gym.generator.polish.residual_jacobian`): at node q
    ``J_q = sum_r (L^T C_r) phi_r^T / T^r`` with ``C_(s-1) = I`` and, for s = 3,
    ``C_0 = H(V' + D1) + G(V') + G(V) (H(V) + G(V))``, ``C_1 = H(V) + 2 G(V)``; for s = 2
    ``C_0 = H(V) + G(V)``. ``C``, ``B`` (s, 6, 6, Q), ``Gp``, ``Hp`` (3, 6, 6, Q), ``D`` (5, 6, Q) scratch."""
    nc, Q = PMkT.shape[1], PMkT.shape[2]
    if s >= 2:
        _g_h_planes(gamma, V[0], Gp[0], Hp[0])
        if s == 2:
            for i in range(6):
                for j in range(6):
                    for q in range(Q):
                        C[0, i, j, q] = Hp[0, i, j, q] + Gp[0, i, j, q]
        else:
            D1, w = D[1], D[2]
            for i in range(6):  # D1 = V' + G(V) V, w = V' + D1
                for q in range(Q):
                    D1[i, q] = V[1, i, q]
                for k in range(6):
                    for q in range(Q):
                        D1[i, q] += Gp[0, i, k, q] * V[0, k, q]
                for q in range(Q):
                    w[i, q] = V[1, i, q] + D1[i, q]
            _g_h_planes(gamma, V[1], Gp[1], Hp[1])  # G(V') (its H unused)
            _g_h_planes(gamma, w, Gp[2], Hp[2])  # H(V' + D1) (its G unused)
            for i in range(6):
                for j in range(6):
                    for q in range(Q):
                        Hp[1, i, j, q] = Hp[0, i, j, q] + Gp[0, i, j, q]  # H(V) + G(V)
            for i in range(6):
                for j in range(6):
                    c0, c1 = C[0, i, j], C[1, i, j]
                    h2, g1, h1, g0 = Hp[2, i, j], Gp[1, i, j], Hp[1, i, j], Gp[0, i, j]
                    for q in range(Q):
                        c0[q] = h2[q] + g1[q]
                        c1[q] = h1[q] + g0[q]
                    for k in range(6):
                        gk, hk = Gp[0, i, k], Hp[1, k, j]
                        for q in range(Q):
                            c0[q] += gk[q] * hk[q]
    f = D[3, 0]
    sq = math.sqrt(T)
    for r in range(s):  # B[r] = L^T C[r] sqrt(T) w_q^(1/2) / T^r (C[s-1] = I)
        inv = sq / T ** r
        for q in range(Q):
            f[q] = sw[q] * inv
        for o in range(6):
            for i in range(6):
                bv = B[r, o, i]
                if r == s - 1:
                    lio = L[i, o]
                    for q in range(Q):
                        bv[q] = lio * f[q]
                else:
                    for q in range(Q):
                        bv[q] = 0.0
                    for p in range(6):
                        lpo = L[p, o]
                        cv = C[r, p, i]
                        for q in range(Q):
                            bv[q] += lpo * cv[q]
                    for q in range(Q):
                        bv[q] *= f[q]
    for i in range(6):
        for l in range(nc):
            Jr = Jt[i * nc + l]
            for o in range(6):
                Bq = B[0, o, i]
                Pq = PMkT[0, l]
                for q in range(Q):
                    Jr[o * Q + q] = Bq[q] * Pq[q]
                for r in range(1, s):
                    Bq = B[r, o, i]
                    Pq = PMkT[r, l]
                    for q in range(Q):
                        Jr[o * Q + q] += Bq[q] * Pq[q]


@njit_sum
def _dyn_rows(a, T, Pd, PMd, bounds, wsc, R0, dR, free, nv, Jd, Rd):
    """The limit rows that enter the step (active at T, or with a nonzero ``log T`` difference) into
    the columns of ``Jd`` (the Jacobian transposed) and ``Rd``; returns their number."""
    nord, Mp, n1 = Pd.shape
    nc = PMd.shape[2]
    m = 0
    x = np.empty(6)
    for o in range(nord):
        inv = 1.0 / T ** o
        for k in range(Mp):
            for part in range(2):
                row = (o * Mp + k) * 2 + part
                r0 = R0[row]
                dr = dR[row] if free else 0.0
                if r0 == 0.0 and dr == 0.0:
                    continue
                for col in range(Jd.shape[0]):
                    Jd[col, m] = 0.0
                if r0 > 0.0:
                    nrm = 0.0
                    for i in range(3 * part, 3 * part + 3):
                        acc = 0.0
                        for j in range(n1):
                            acc += Pd[o, k, j] * a[i, j]
                        x[i] = acc * inv
                        nrm += x[i] * x[i]
                    nrm = max(math.sqrt(nrm), 1e-300)
                    for i in range(3 * part, 3 * part + 3):
                        u = wsc * x[i] / nrm / bounds[o, part] * inv
                        for l in range(nc):
                            Jd[i * nc + l, m] = u * PMd[o, k, l]
                if free:
                    Jd[nv, m] = dr
                Rd[m] = r0
                m += 1
    return m


@njit_sum
def _normal_add(Jt, R, m, H, g):
    """``H += Jt[:, :m] Jt[:, :m]^T`` and ``g += Jt[:, :m] R[:m]``."""
    n = Jt.shape[0]
    for i in range(n):
        acc = 0.0
        for q in range(m):
            acc += Jt[i, q] * R[q]
        g[i] += acc
        for j in range(i, n):
            acc = 0.0
            for q in range(m):
                acc += Jt[i, q] * Jt[j, q]
            H[i, j] += acc
            if j != i:
                H[j, i] += acc


@njit_sum
def _kkt_solve(Hm, mu, floor, Jp, g, r, sol, Lc, Y, S, y):
    """The damped KKT system ``[[H + mu diag(max(diag H, floor)), Jp^T], [Jp, 0]] [d; lam] = [-g; -r]``
    into ``sol`` (nx + 6) by the Schur complement: Cholesky ``H_d = Lc Lc^T``, ``Y = H_d^-1 [Jp^T | g]``,
    ``(Jp Z) lam = r - Jp z`` (``Z``, ``z`` the rows of Y), ``d = -z - Z lam``. Returns False
    (``sol`` untouched) where ``H_d`` is not numerically positive definite. ``Y`` is (7, nx)."""
    nx = Hm.shape[0]
    for j in range(nx):
        for i in range(j, nx):
            acc = Hm[i, j]
            if i == j:
                acc += mu * max(Hm[j, j], floor)
            for k in range(j):
                acc -= Lc[i, k] * Lc[j, k]
            if i == j:
                if not acc > 0.0:
                    return False
                Lc[j, j] = math.sqrt(acc)
            else:
                Lc[i, j] = acc / Lc[j, j]
    for m in range(7):  # right-hand sides as rows: Jp's rows, then g
        for i in range(nx):
            Y[m, i] = Jp[m, i] if m < 6 else g[i]
        for i in range(nx):  # forward: Lc y = b
            acc = Y[m, i]
            for k in range(i):
                acc -= Lc[i, k] * Y[m, k]
            Y[m, i] = acc / Lc[i, i]
        for i in range(nx - 1, -1, -1):  # back: Lc^T x = y, by columns of Lc^T (rows of Lc)
            xi = Y[m, i] / Lc[i, i]
            Y[m, i] = xi
            for k in range(i):
                Y[m, k] -= Lc[i, k] * xi
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(nx):
                acc += Jp[i, k] * Y[j, k]
            S[i, j] = acc
        acc = r[i]
        for k in range(nx):
            acc -= Jp[i, k] * Y[6, k]
        y[i, 0] = acc
    solve_into(S, y)
    for k in range(nx):
        acc = -Y[6, k]
        for j in range(6):
            acc -= Y[j, k] * y[j, 0]
        sol[k] = acc
    for j in range(6):
        sol[nx + j] = y[j, 0]
    return True


@njit
def polish_kernel(A, powers, M, c, T, goal, W, Winv, L, gamma, PkT, PMkT, sw, Pd, PMd, bounds, VT, wphi,
                  s, free, alpha_t, h_t, phases, dyn_weight, lo_T, hi_T, iterations, mu0, rtol,
                  e_floor, mu_min, mu_max, mu_conv, c_out, T_out, J_out, J0_out, E0_out, iters_out, lo, hi):
    """Polish problems ``[lo, hi)``: A (B, P, 6, n+1) the completion at ``c = 0`` as a Laurent
    polynomial in T (``powers`` (P,); one power 0 for a fixed T), M (n_c, n+1), c (B, 6, n_c) start,
    T (B,), goal (B, 4, 4) goal poses (re-orthonormalised here, as ``exp(log(goal))``), W/Winv/L
    (B, 6, 6) metrics, their inverses and Cholesky factors, gamma (B, 6, 6, 6) Christoffel arrays,
    PkT (s, n+1, Q) / PMkT (s, n_c, Q) the node powers' derivatives (and times ``M^T``), node axis
    last, sw (Q,) square-root weights, Pd (orders, Mp, n+1) / PMd the limit grid's, bounds
    (orders, 2), VT (n+1, 2 N) Magnus node powers, wphi (N + 1, n_c) the Simpson-weighted free basis
    on the grid, ``h_t`` the central-difference step in log T, ``phases`` (n_phases,) int: one
    polish per entry, each from the last one's result, with the limit penalty where the entry is 1,
    ``iterations`` (n_phases,) int their step budgets. Writes the returned iterate into c_out /
    T_out, its objective into J_out (the last phase's), the start's objective and pose error into
    J0_out / E0_out (the first phase's) and the accepted steps of all phases into iters_out."""
    nc, n1 = M.shape
    nv = 6 * nc
    nx = nv + (1 if free else 0)
    Q = PkT.shape[2]
    ne = 6 * Q
    nd = Pd.shape[0] * Pd.shape[1] * 2
    nN = VT.shape[1] // 2
    # scratch
    a = np.empty((6, n1))
    V = np.empty((s, 6, Q))
    tmp = np.empty((5, 6, Q))
    R = np.empty(ne + nd)
    Rp = np.empty(ne + nd)
    Rm = np.empty(ne + nd)
    dR = np.zeros(ne + nd)
    Jt = np.zeros((nx, ne))
    Jd = np.zeros((nx, nd + 1))
    Hm = np.empty((nx, nx))
    Rd = np.zeros(nd + 1)
    Cm = np.empty((s, 6, 6, Q))
    Bm = np.empty((s, 6, 6, Q))
    Gx = np.empty((3, 6, 6, Q))
    Hx = np.empty((3, 6, 6, Q))
    X = np.empty((6, 2 * nN))
    P = np.empty((N_PLANES, nN))
    G = np.empty((nN + 1, 4, 4))
    gT = np.empty((4, 4))
    gib = np.zeros((4, 4))
    r = np.empty(6)
    rp = np.empty(6)
    rm = np.empty(6)
    S = np.empty((6, 3 * nc))
    Aj = np.empty((6, 6))
    Rh = np.empty((3, 3))
    Jl = np.empty((6, 6))
    rneg = np.empty(6)
    scratch = np.empty((8, 3, 3))
    Jp = np.zeros((6, nx))
    K = np.zeros((nx + 6, nx + 6))
    rhs = np.empty((nx + 6, 1))
    sol = np.empty(nx + 6)
    Lc = np.zeros((nx, nx))
    Yk = np.empty((7, nx))
    Sk = np.empty((6, 6))
    yk = np.empty((6, 1))
    g = np.empty(nx)
    cand = np.empty((6, nc))
    ci = np.empty((6, nc))
    best_c = np.empty((6, nc))
    Kc = np.empty((6, 6))
    JJ = np.empty((6, 6))
    y = np.empty((6, 1))
    for b in range(lo, hi):
        Ab, Wb, Lb, gb = A[b], W[b], L[b], gamma[b]
        goal_inverse(goal[b], r, gT, gib)
        for i in range(6):
            for l in range(nc):
                ci[i, l] = c[b, i, l]
        Ti = T[b]
        its = 0
        best_J = 0.0
        for ph in range(phases.shape[0]):
            with_dyn = phases[ph] != 0
            nr = ne + (nd if with_dyn else 0)
            wsc = 0.0
            if with_dyn:  # the penalty weight, relative to the start's plain objective
                _coefficients(Ab, powers, Ti, ci, M, a)
                o0 = _energy_residuals(a, Ti, Lb, gb, PkT, sw, s, V, R, tmp) + (alpha_t * Ti if free else 0.0)
                wsc = math.sqrt(dyn_weight * max(o0, 1e-12) / Pd.shape[1])

            # objective and pose error of the start
            Jc = _objective(Ab, powers, Ti, ci, M, a, Lb, gb, PkT, sw, s, V, R, tmp, with_dyn, Pd, bounds, wsc, ne,
                            free, alpha_t)
            ec = _pose(a, Ti, VT, gib, Wb, X, P, G, gT, r)
            if ph == 0:
                J0_out[b] = Jc
                E0_out[b] = ec
            e_ok = max(10.0 * ec, e_floor)
            best_c[:, :] = ci
            best_T = Ti
            best_J = Jc
            mu = mu0
            rho = 0.0
            # R, V, G and r hold the current iterate's residuals, node twists, grid poses and pose
            # residual (from the start above, later from the accepted candidate's merit); after a
            # rejected step the iterate is unchanged, so the linearisation (H, g, Jp, r) is kept and
            # only the damping changes
            fresh = True
            for _ in range(iterations[ph]):
                if fresh:  # --- the linearisation at (ci, Ti)
                    _coefficients(Ab, powers, Ti, ci, M, a)
                    _energy_jacobian(V, Ti, Lb, gb, PMkT, sw, s, Jt, Cm, Bm, Gx, Hx, tmp)
                    _linearize(G, r, Ti, wphi, S, Aj, Rh, Jl, rneg, scratch)
                    for i in range(6):  # Jp = A [[SR, 0], [SD, SR]] (columns of c's layout)
                        for j in range(3):
                            for l in range(nc):
                                col = j * nc + l
                                acc = 0.0
                                acc2 = 0.0
                                for p in range(6):
                                    acc += Aj[i, p] * S[p, col]
                                for p in range(3):
                                    acc2 += Aj[i, 3 + p] * S[p, col]
                                Jp[i, col] = acc
                                Jp[i, (j + 3) * nc + l] = acc2
                    if free:  # the log T column by central differences
                        Tp, Tm = Ti * math.exp(h_t), Ti * math.exp(-h_t)
                        _coefficients(Ab, powers, Tp, ci, M, a)
                        _energy_residuals(a, Tp, Lb, gb, PkT, sw, s, V, Rp, tmp)
                        if with_dyn:
                            _dyn_residuals(a, Tp, Pd, bounds, wsc, Rp, ne)
                        _pose(a, Tp, VT, gib, Wb, X, P, G, gT, rp)
                        _coefficients(Ab, powers, Tm, ci, M, a)
                        _energy_residuals(a, Tm, Lb, gb, PkT, sw, s, V, Rm, tmp)
                        if with_dyn:
                            _dyn_residuals(a, Tm, Pd, bounds, wsc, Rm, ne)
                        _pose(a, Tm, VT, gib, Wb, X, P, G, gT, rm)
                        for k in range(nr):
                            dR[k] = (Rp[k] - Rm[k]) / (2.0 * h_t)
                        for k in range(ne):
                            Jt[nv, k] = dR[k]
                        for i in range(6):
                            Jp[i, nv] = (rp[i] - rm[i]) / (2.0 * h_t)
                        _coefficients(Ab, powers, Ti, ci, M, a)  # back at T for the limit rows
                    Hm[:, :] = 0.0
                    g[:] = 0.0
                    _normal_add(Jt, R, ne, Hm, g)
                    if with_dyn:
                        m = _dyn_rows(a, Ti, Pd, PMd, bounds, wsc, R[ne:], dR[ne:], free, nv, Jd, Rd)
                        if m > 0:
                            _normal_add(Jd, Rd, m, Hm, g)
                    if free:  # the time residual sqrt(alpha_t T): d / d log T = sqrt(alpha_t T) / 2
                        rt = math.sqrt(alpha_t * Ti)
                        Hm[nv, nv] += 0.25 * rt * rt
                        g[nv] += 0.5 * rt * rt
                    dmax = 0.0
                    for k in range(nx):
                        dmax = max(dmax, Hm[k, k])
                    for i in range(6):  # the second-order correction's Jc Jc^T (Jc = Jp[:, :nv])
                        for j in range(6):
                            acc = 0.0
                            for k in range(nv):
                                acc += Jp[i, k] * Jp[j, k]
                            JJ[i, j] = acc
                    fresh = False
                if not _kkt_solve(Hm, mu, 1e-12 * dmax, Jp, g, r, sol, Lc, Yk, Sk, yk):
                    # not numerically positive definite: the whole KKT system by elimination
                    for i in range(nx + 6):
                        for j in range(nx + 6):
                            K[i, j] = 0.0
                    for i in range(nx):
                        for j in range(nx):
                            K[i, j] = Hm[i, j]
                        K[i, i] += mu * max(Hm[i, i], 1e-12 * dmax)
                        rhs[i, 0] = -g[i]
                    for i in range(6):
                        for j in range(nx):
                            K[nx + i, j] = Jp[i, j]
                            K[j, nx + i] = Jp[i, j]
                        rhs[nx + i, 0] = -r[i]
                    solve_into(K, rhs)
                    for i in range(nx + 6):
                        sol[i] = rhs[i, 0]
                # exact-penalty weight: above the multipliers' size in the W^-1 norm
                lw = 0.0
                for i in range(6):
                    for j in range(6):
                        lw += sol[nx + i] * Winv[b, i, j] * sol[nx + j]
                rho = max(rho, 2.0 * math.sqrt(max(lw, 0.0)))
                m_old = Jc + rho * math.sqrt(ec)
                # --- the candidate, its second-order correction, its merit
                for i in range(6):
                    for l in range(nc):
                        cand[i, l] = ci[i, l] + sol[i * nc + l]
                T_c = Ti
                if free:
                    T_c = math.exp(min(max(math.log(Ti) + min(max(sol[nv], -0.3), 0.3), lo_T), hi_T))
                _coefficients(Ab, powers, T_c, cand, M, a)
                _pose(a, T_c, VT, gib, Wb, X, P, G, gT, rp)
                for i in range(6):  # soc = Jc^T (Jc Jc^T)^-1 r(cand)
                    for j in range(6):
                        Kc[i, j] = JJ[i, j]
                    y[i, 0] = rp[i]
                solve_into(Kc, y)
                for i in range(6):
                    for l in range(nc):
                        k = i * nc + l
                        acc = 0.0
                        for p in range(6):
                            acc += Jp[p, k] * y[p, 0]
                        cand[i, l] -= acc
                J_new = _objective(Ab, powers, T_c, cand, M, a, Lb, gb, PkT, sw, s, V, Rp, tmp, with_dyn, Pd, bounds,
                                   wsc, ne, free, alpha_t)
                e_new = _pose(a, T_c, VT, gib, Wb, X, P, G, gT, rp)
                m_new = J_new + rho * math.sqrt(e_new)
                ok = math.isfinite(m_new) and m_new < m_old
                mui = mu
                if ok:
                    ci[:, :] = cand
                    Ti = T_c
                    Jc = J_new
                    ec = e_new
                    for k in range(nr):  # V and G are the candidate's already
                        R[k] = Rp[k]
                    for i in range(6):
                        r[i] = rp[i]
                    fresh = True
                    if J_new < best_J and e_new <= e_ok:
                        best_c[:, :] = cand
                        best_T = T_c
                        best_J = J_new
                    mu = mui * 0.1
                    its += 1
                else:
                    mu = mui * 10.0
                mu = min(mu_max, max(mu_min, mu))
                if rtol > 0.0:
                    small = ok and mui <= mu_conv and e_new <= e_ok and (m_old - m_new <= rtol * abs(m_new))
                    flat = ec <= e_ok and abs(m_new - m_old) <= rtol * abs(m_old)
                    stuck = (not ok) and (mui >= mu_max or flat)
                    if small or stuck:
                        break
            ci[:, :] = best_c  # the next phase starts from this one's result
            Ti = best_T
        for i in range(6):
            for l in range(nc):
                c_out[b, i, l] = best_c[i, l]
        T_out[b] = best_T
        J_out[b] = best_J
        iters_out[b] = its
