import pytest
import torch

from se3gym.generator.stiffness import excess_spectrum, tangent_spectrum

F64 = torch.float64


def _problem(B=4, n=12, m=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, n, n, generator=g, dtype=F64)
    H = A @ A.transpose(-1, -2) + 0.1 * torch.eye(n, dtype=F64)
    Jp = torch.randn(B, m, n, generator=g, dtype=F64)
    return H, Jp, g


def test_tangent_norm_and_eigenvalues_match_the_projected_hessian():
    H, Jp, g = _problem()
    dc = torch.randn(H.shape[:2], generator=g, dtype=F64)
    out = tangent_spectrum(H, Jp, dc, top_k=(1, 2, 9))
    # the orthogonal projector onto the null space of Jp, formed independently of the SVD basis
    P = torch.eye(12, dtype=F64) - torch.linalg.pinv(Jp) @ Jp
    torch.testing.assert_close(out["h_norm"], (dc[:, None] @ P @ H @ P @ dc[..., None]).flatten(), rtol=1e-10, atol=0)
    ev = torch.linalg.eigvalsh(P @ H @ P).flip(-1)[:, :9]  # 3 zero eigenvalues on the normal space
    torch.testing.assert_close(out["lam"], ev, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["normal"], 1 - (P @ dc[..., None]).square().sum((-1, -2)) / dc.square().sum(-1))
    s = out["share"]
    assert bool((s[:, 1:] >= s[:, :-1]).all()) and bool((s <= 1 + 1e-12).all())
    torch.testing.assert_close(s[:, -1], torch.ones(4, dtype=F64))  # all 9 tangent directions


def test_an_error_along_known_directions_gets_their_shares():
    H, Jp, _ = _problem(B=1)
    P = torch.eye(12, dtype=F64) - torch.linalg.pinv(Jp[0]) @ Jp[0]
    lam, V = torch.linalg.eigh(P @ H[0] @ P)
    lam, V = lam.flip(-1), V.flip(-1)  # the first 9 columns span the tangent (P's zero modes last)
    normal = torch.linalg.pinv(Jp[0]) @ torch.tensor([1.0, -2.0, 0.5], dtype=F64)  # in Jp's row space
    dc = 2.0 * V[:, 1] + 1.0 * V[:, 4] + normal  # the 2nd and 5th stiffest, and a normal part
    out = tangent_spectrum(H, Jp, dc[None], top_k=(1, 2, 4, 5))
    q1, q4 = lam[1] * 4.0, lam[4] * 1.0
    want = torch.stack([torch.zeros((), dtype=F64), q1, q1, q1 + q4]) / (q1 + q4)
    torch.testing.assert_close(out["share"][0], want, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(out["h_norm"][0], q1 + q4, rtol=1e-9, atol=0)
    torch.testing.assert_close(out["normal"][0], normal.square().sum() / dc.square().sum(), rtol=1e-9, atol=0)


def test_bad_shapes_and_counts_are_named():
    H, Jp, _ = _problem()
    with pytest.raises(ValueError, match="expected H"):
        tangent_spectrum(H, Jp, torch.zeros(4, 11, dtype=F64))
    with pytest.raises(ValueError, match="top_k"):
        tangent_spectrum(H, Jp, torch.zeros(4, 12, dtype=F64), top_k=(10,))


def test_network_plans_against_their_energy_optimum():
    from se3gym.bench.methods import benchmark_problems
    from se3gym.generator import Generator
    from se3gym.trajectory import n_free

    gen = Generator.pretrained()
    ps = benchmark_problems("WB", 3, 0)
    out = excess_spectrum(gen, ps, iterations=40)
    # the optimum at the network's T is no worse than the network's plan; the tangent is 6 n_c - 6 wide
    assert bool((out["energy_ratio"] >= 1 - 1e-9).all()), out["energy_ratio"]
    assert out["lam"].shape == (3, 6 * n_free(gen.cfg.degree, gen.s) - 6)
    assert bool(torch.isfinite(out["share"]).all()) and bool((out["share"][:, -1] <= 1 + 1e-12).all())
