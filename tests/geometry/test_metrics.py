"""Metric families: constructors, pullback identities, sampling ranges, embedding, checks."""
import numpy as np
import pytest
import torch

from se3gym.geometry import metrics, se3, so3
from se3gym.geometry.lie import Ad


def body(gen, n=16, dtype=torch.float64):
    return metrics.sample_params(n, gen, dtype)


def offset_frame(Q, c):
    h = torch.eye(4, dtype=Q.dtype).repeat(Q.shape[:-2] + (1, 1))
    h[..., :3, :3], h[..., :3, 3] = Q, c
    return h


def test_constructors_match_design_blocks(gen):
    p = body(gen)
    H, m, B, Q, c = p["H"], p["m"], p["B"], p["Q"], p["c"]
    Hd = torch.diag_embed(H)
    eye = torch.eye(3, dtype=H.dtype).expand(len(m), 3, 3)
    Z = torch.zeros_like(eye)
    mm = m[:, None, None]
    torch.testing.assert_close(metrics.W0(2.0, 3.0), torch.diag(torch.tensor([2.0] * 3 + [3.0] * 3, dtype=torch.float64)))
    torch.testing.assert_close(metrics.WH(H, m), torch.cat((torch.cat((Hd, Z), -1), torch.cat((Z, mm * eye), -1)), -2))
    torch.testing.assert_close(metrics.WB(H, B), torch.cat((torch.cat((Hd, Z), -1), torch.cat((Z, B), -1)), -2))
    # the docs/design.md forms are symmetric as written
    for W in (metrics.WC(H, m, Q, c), metrics.WCB(H, B, Q, c)):
        torch.testing.assert_close(W, W.transpose(-1, -2), rtol=0, atol=1e-15)
        metrics.check_metric(W)


def test_displaced_metrics_are_pullbacks_by_offset_frame(gen, dtype):
    p = body(gen, dtype=dtype)
    H, m, B, Q, c = p["H"], p["m"], p["B"], p["Q"], p["c"]
    h = offset_frame(Q, c)
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(metrics.WC(H, m, Q, c), metrics.pullback(metrics.WH(H, m), h), **tol)
    torch.testing.assert_close(metrics.WCB(H, B, Q, c), metrics.pullback(metrics.WB(H, B), h), **tol)
    mI = m[:, None, None] * torch.eye(3, dtype=dtype)
    torch.testing.assert_close(metrics.WCB(H, mI, Q, c), metrics.WC(H, m, Q, c), **tol)


def test_wc_is_kinetic_energy_of_displaced_frame(gen):
    """xi^T WC xi = w^T Q^T H Q w + m |v - w x Q^T c|^2: CoM at -Q^T c in the displaced frame."""
    p = body(gen)
    xi = torch.randn(len(p["m"]), 6, generator=gen, dtype=torch.float64)
    w, v = xi[:, :3], xi[:, 3:]
    W = metrics.WC(p["H"], p["m"], p["Q"], p["c"])
    cq = (p["Q"].transpose(-1, -2) @ p["c"][..., None])[..., 0]
    Qw = (p["Q"] @ w[..., None])[..., 0]
    ke = (Qw * p["H"] * Qw).sum(-1) + p["m"] * (v - torch.linalg.cross(w, cq)).pow(2).sum(-1)
    torch.testing.assert_close((xi[:, None, :] @ W @ xi[..., None])[:, 0, 0], ke)


def test_samples_spd_all_families(dtype, gen):
    for fam in metrics.FAMILIES:
        for units in ("body", "si"):
            W = metrics.sample(fam, 200, gen, dtype, units=units)
            assert W.shape == (200, 6, 6) and W.dtype == dtype
            metrics.check_metric(W)
            assert bool((torch.linalg.eigvalsh(W)[:, 0] > 0).all())
    with pytest.raises(ValueError, match="family"):
        metrics.sample("WX", 3)
    with pytest.raises(ValueError, match="units"):
        metrics.sample("W0", 3, units="furlongs")


def test_sample_params_in_documented_ranges(gen):
    p = body(gen, n=5000)
    m, L, axes, H, B, Q, c = (p[k] for k in ("m", "L", "axes", "H", "B", "Q", "c"))
    assert bool(((m >= 1e-3) & (m <= 10.0)).all()) and bool(((L >= 0.01) & (L <= 1.0)).all())
    torch.testing.assert_close(axes.amax(-1), L / 2)
    assert bool((axes.amin(-1) >= 0.25 * L / 2 * (1 - 1e-12)).all())
    # physical inertia: triangle inequality of principal moments
    assert bool((H.sum(-1, keepdim=True) - H >= H * (1 - 1e-12)).all())
    beta = torch.linalg.eigvalsh(B / m[:, None, None])
    assert bool(((beta >= 0.25 * (1 - 1e-9)) & (beta <= 4.0 * (1 + 1e-9))).all())
    assert bool(so3.is_rotation(Q).all()) and bool((c.norm(dim=-1) <= L * (1 + 1e-12)).all())
    # the ranges are covered, not just respected
    assert m.min() < 2e-3 and m.max() > 5 and L.min() < 0.02 and L.max() > 0.5


def test_body_units_blocks(gen):
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    W = metrics.sample("WH", 2000, g1)
    p = metrics.sample_params(2000, g2)
    torch.testing.assert_close(W[:, :3, :3].diagonal(dim1=-2, dim2=-1), p["H"] / (p["m"] * p["L"] ** 2)[:, None])
    rot = W[:, :3, :3].diagonal(dim1=-2, dim2=-1)
    assert bool(((rot >= 0.00625 * (1 - 1e-9)) & (rot <= 0.1 * (1 + 1e-9))).all())
    torch.testing.assert_close(W[:, 3:, 3:], torch.eye(3, dtype=W.dtype).expand(2000, 3, 3))
    # body units convert back to SI exactly
    W_si = metrics.from_params("WCB", p)
    W_b = metrics.sample("WCB", 2000, torch.Generator().manual_seed(7))
    back = metrics.change_length_unit(W_b, 1.0 / p["L"]) * p["m"][:, None, None]
    torch.testing.assert_close(back, W_si)
    assert float(metrics.condition_number(W_b).max()) < 1e4 < float(metrics.condition_number(W_si).max())


def test_change_length_unit_energy(gen):
    W = metrics.sample("WC", 10, gen, units="si")
    ell = torch.rand(10, generator=gen, dtype=torch.float64) + 0.1
    xi = torch.randn(10, 6, generator=gen, dtype=torch.float64)
    xi2 = torch.cat((xi[:, :3], xi[:, 3:] / ell[:, None]), -1)
    W2 = metrics.change_length_unit(W, ell)
    e1 = (xi[:, None, :] @ W @ xi[..., None])[:, 0, 0]
    e2 = (xi2[:, None, :] @ W2 @ xi2[..., None])[:, 0, 0]
    torch.testing.assert_close(e1, ell**2 * e2)


def test_sampling_reproducible(gen):
    a = metrics.sample("WCB", 5, torch.Generator().manual_seed(3))
    b = metrics.sample("WCB", 5, torch.Generator().manual_seed(3))
    c = metrics.sample("WCB", 5, torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)


def test_condition_number_and_filter(gen):
    W = metrics.sample("WCB", 400, gen, units="si")
    k = metrics.condition_number(W)
    torch.testing.assert_close(k, torch.from_numpy(np.linalg.cond(W.numpy())), rtol=1e-8, atol=0)
    cap = float(k.median())
    mask = metrics.well_conditioned(W, cap)
    assert 0 < int(mask.sum()) < 400 and bool((k[mask] <= cap).all()) and bool((k[~mask] > cap).all())
    Wf = metrics.sample("WCB", 300, gen, units="si", max_cond=cap)
    assert bool((metrics.condition_number(Wf) <= cap).all())
    bad = -torch.eye(6, dtype=torch.float64)
    assert torch.isinf(metrics.condition_number(bad))


def test_embed_round_trip_and_order(dtype, gen):
    W = metrics.sample("WC", 50, gen, dtype)
    z = metrics.embed(W, delta=1e-6)
    assert z.shape == (50, 21) and z.dtype == dtype
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(metrics.unembed(z), metrics.regularize(W, 1e-6), **tol)
    L = torch.linalg.cholesky(metrics.regularize(W, 1e-6))
    torch.testing.assert_close(z[:, 0], L[:, 0, 0]), torch.testing.assert_close(z[:, 1], L[:, 1, 0])
    torch.testing.assert_close(z[:, 2], L[:, 1, 1]), torch.testing.assert_close(z[:, 20], L[:, 5, 5])
    assert metrics.embed(W[0]).shape == (21,) and metrics.embed(W.reshape(5, 10, 6, 6)).shape == (5, 10, 21)
    asym = W[0] + 0.1 * torch.triu(torch.ones(6, 6, dtype=dtype), 1)
    torch.testing.assert_close(metrics.regularize(asym, 0.5), 0.5 * (asym + asym.T) + 0.5 * torch.eye(6, dtype=dtype))


def test_check_metric_rejects_bad_input():
    W = metrics.W0(1.0, 2.0)
    metrics.check_metric(W)
    ns = W.clone()
    ns[0, 1] = 0.3
    with pytest.raises(ValueError, match="not symmetric"):
        metrics.check_metric(ns)
    with pytest.raises(ValueError, match="not positive definite"):
        metrics.check_metric(torch.diag(torch.tensor([1.0, 1, 1, 1, 1, -1], dtype=torch.float64)))
    with pytest.raises(ValueError, match="NaN"):
        metrics.check_metric(torch.full((6, 6), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(\.\.\., 6, 6\)"):
        metrics.check_metric(torch.eye(5, dtype=torch.float64))
    with pytest.raises(ValueError, match="torch.Tensor"):
        metrics.check_metric(np.eye(6))
    with pytest.raises(ValueError, match="float32 or float64"):
        metrics.check_metric(torch.eye(6, dtype=torch.int32))
    with pytest.raises(ValueError, match="not positive definite"):
        metrics.embed(-torch.eye(6, dtype=torch.float64))


def test_constructors_reject_bad_input(gen):
    p = body(gen, n=2)
    H, m, B, Q, c = p["H"], p["m"], p["B"], p["Q"], p["c"]
    with pytest.raises(ValueError, match="m must be"):
        metrics.WH(H, -m)
    with pytest.raises(ValueError, match="H must be"):
        metrics.WB(-H, B)
    with pytest.raises(ValueError, match="B must be positive definite"):
        metrics.WB(H, -B)
    with pytest.raises(ValueError, match="B must be symmetric"):
        metrics.WCB(H, B + torch.triu(torch.ones(3, 3, dtype=B.dtype), 1), Q, c)
    with pytest.raises(ValueError, match="Q"):
        metrics.WC(H, m, 2 * Q, c)
    with pytest.raises(ValueError, match=r"c must have shape"):
        metrics.WC(H, m, Q, c[:, :2])
    with pytest.raises(ValueError, match="a must be"):
        metrics.W0(0.0, 1.0)
    h = se3.exp(torch.randn(6, generator=gen, dtype=torch.float64))
    W = metrics.WH(H[0], m[0])
    torch.testing.assert_close(metrics.pullback(W, h), Ad(h).T @ W @ Ad(h))
