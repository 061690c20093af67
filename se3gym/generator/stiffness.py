"""Where a network plan's excess energy lies: the stiff directions of ``J_s`` at the network's T.

For each problem the raw head output ``c`` is compared with ``c*``, the energy optimum at the
network's own duration with the terminal pose held (the unconstrained energy polish of
:mod:`se3gym.generator.polish`, run to convergence). At ``c*`` the energy's Gauss-Newton Hessian
``H = 2 J_R^T J_R`` is restricted to the tangent of the pose constraint (``N``: an orthonormal basis
of the null space of the pose Jacobian ``J_p``, ``6 n_c - 6`` directions) and diagonalised,
``N^T H N = Q diag(lam) Q^T`` (``lam`` descending). The error ``dc = c - c*`` is split into the
tangent coordinates ``z = Q^T N^T dc`` and the normal part; its ``H``-norm on the tangent,
``|dc|_H^2 = sum_i lam_i z_i^2``, is what the energy sees to second order, and
:func:`excess_spectrum` reports which share of it the ``k`` stiffest directions hold.

A network that misses the optimum evenly spreads that share over many directions; one whose error
sits in a few stiff directions (the anisotropic families, ``assets/MODEL.md``) is a case for outputs
in those directions' coordinates, or for a solve step along them.

``python -m se3gym.generator.stiffness`` prints the figures on the methods-benchmark problems.
"""
from __future__ import annotations

import torch
from torch import Tensor


#: Numbers of stiffest directions whose share is reported.
TOP_K = (1, 3, 6, 12)


def tangent_spectrum(H: Tensor, Jp: Tensor, dc: Tensor, top_k=TOP_K) -> dict[str, Tensor]:
    """Shares of ``|dc|_H^2`` on the tangent of the constraint held by the stiffest directions.

    Args:
        H: (B, n, n) symmetric positive semi-definite Hessians.
        Jp: (B, m, n) constraint Jacobians of full row rank m < n.
        dc: (B, n) errors.
        top_k: numbers of directions (each <= n - m).

    Returns:
        ``share`` (B, len(top_k)): the part of ``sum_i lam_i z_i^2`` in the ``k`` largest ``lam_i``;
        ``lam`` (B, n - m) the tangent eigenvalues (descending); ``h_norm`` (B,) ``|dc|_H^2`` on the
        tangent; ``normal`` (B,) the share of ``|dc|^2`` normal to the tangent.
    """
    if H.dim() != 3 or H.shape[-1] != H.shape[-2] or Jp.shape[:1] + Jp.shape[2:] != H.shape[:2] or dc.shape != H.shape[:2]:
        raise ValueError(f"expected H (B, n, n), Jp (B, m, n), dc (B, n); got {tuple(H.shape)}, "
                         f"{tuple(Jp.shape)}, {tuple(dc.shape)}")
    m, n = Jp.shape[-2:]
    if any(k < 1 or k > n - m for k in top_k):
        raise ValueError(f"top_k must lie in 1..{n - m}, got {tuple(top_k)}")
    N = torch.linalg.svd(Jp, full_matrices=True).Vh[:, m:].transpose(-1, -2)  # (B, n, n - m)
    lam, Q = torch.linalg.eigh(N.transpose(-1, -2) @ H @ N)
    lam, Q = lam.flip(-1), Q.flip(-1)
    t = (N.transpose(-1, -2) @ dc[..., None]).squeeze(-1)  # tangent coordinates in the basis N
    z = (Q.transpose(-1, -2) @ t[..., None]).squeeze(-1)
    q = lam.clamp_min(0.0) * z.square()
    total = q.sum(-1)
    share = torch.stack([q[..., :k].sum(-1) for k in top_k], -1) / total.clamp_min(torch.finfo(q.dtype).tiny)[..., None]
    normal = 1.0 - t.square().sum(-1) / dc.square().sum(-1).clamp_min(torch.finfo(dc.dtype).tiny)
    return {"share": share, "lam": lam, "h_norm": total, "normal": normal}


def excess_spectrum(gen, ps, *, iterations: int = 60, n_steps: int = 64, top_k=TOP_K) -> dict[str, Tensor]:
    """Per-problem figures of the module docstring for generator ``gen`` on problems ``ps``.

    Returns:
        :func:`tangent_spectrum`'s figures and ``energy_ratio`` (B,): ``J_s`` of the raw plan over
        ``J_s`` at ``c*`` (both at the network's T).
    """
    from se3gym.generator.plan import _setup64
    from se3gym.generator.polish import _PolishProblem, polish_energy, residual_jacobian
    from se3gym.generator.refine import pose_jacobian

    bd, W = ps.boundary(), ps.W.to(torch.float64)
    with torch.no_grad():
        a0, M, c, T, g = _setup64(gen, gen.raw(bd, W), bd)
        pol = polish_energy(a0, M, c, T, g, W, gen.s, n_steps, iterations=iterations, rtol=1e-6)
        a = a0 + pol.c @ M
        # the polish's own arrays: quadrature rule, Cholesky factors, Christoffel array, goal, pose grid
        prob = _PolishProblem(a0, M, g, W, gen.s, n_steps, None, 0.0)
        _, J = residual_jacobian(a, T, prob.L, gen.s, M, prob.nodes, prob.sw, prob.gamma)
        _, Jp = pose_jacobian(a, T, prob.g_inv, n_steps, M, grid=prob.grid)
        out = tangent_spectrum(2.0 * J.transpose(-1, -2) @ J, Jp, (c - pol.c).flatten(-2), top_k)
    out["energy_ratio"] = pol.initial_energy / pol.energy
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m se3gym.generator.stiffness``: the figures on the methods-benchmark problems."""
    import argparse

    from se3gym.bench.methods import benchmark_problems
    from se3gym.generator import Generator
    from se3gym.generator.data import FAMILIES

    p = argparse.ArgumentParser(prog="python -m se3gym.generator.stiffness", description=main.__doc__)
    p.add_argument("--checkpoint", default=None, help="generator checkpoint (default: the shipped one)")
    p.add_argument("--n", type=int, default=30, help="problems per family (the methods benchmark's, seed 0)")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    gen = Generator.pretrained() if args.checkpoint is None else Generator.load(args.checkpoint)
    print(f"| family | raw J_3 / J_3 at c* (median) | share of \\|dc\\|_H^2 in the top {' / '.join(map(str, TOP_K))} "
          "tangent directions (median) |\n|---|---|---|")
    for fam in FAMILIES:
        r = excess_spectrum(gen, benchmark_problems(fam, args.n, 0))
        share = r["share"].median(0).values
        print(f"| {fam} | {float(r['energy_ratio'].median()):.2f} | {' / '.join(f'{float(s):.2f}' for s in share)} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
