"""The compiled metric features (se3gym.generator._feature_kernels) against the torch reference."""
import pytest
import torch

from se3gym.generator import _feature_kernels as fk
from se3gym.geometry import metrics
from se3gym.trajectory import _kernels

from _gen_helpers import problems, tiny_model

pytestmark = pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba not installed")


@pytest.fixture(autouse=True)
def _compiled_backend():
    """These tests are about the kernels: they run them even where SE3GYM_KERNELS=torch chose the torch paths."""
    with _kernels.use_backend("compiled"):
        yield


def _metrics(n, dtype):
    W = torch.cat([metrics.sample(f, n, generator=torch.Generator().manual_seed(i)) for i, f in
                   enumerate(("W0", "WH", "WB", "WC", "WCB"))]).to(dtype)
    return metrics.regularize(W)  # exactly symmetric in its dtype


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_embedding_and_condition_match_torch(dtype):
    W = _metrics(6, dtype).reshape(5, 6, 6, 6)
    z, cond = fk.metric_summary(W, 1e-6)
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-12)
    assert z.shape == (5, 6, 21) and cond.shape == (5, 6) and z.dtype == dtype
    torch.testing.assert_close(z, metrics.embed(W, 1e-6), **tol)
    torch.testing.assert_close(cond, metrics.condition_number(W), rtol=1e-4 if dtype == torch.float32 else 1e-9, atol=0)
    torch.testing.assert_close(fk.embed(W, 1e-6), z)
    torch.testing.assert_close(fk.condition_number(W), cond)


@pytest.mark.parametrize("bad, message", [
    (lambda W: W.index_put((torch.tensor([1]), torch.tensor([0]), torch.tensor([0])), torch.tensor(float("nan"), dtype=W.dtype)), "contains NaN or Inf"),
    (lambda W: W + torch.triu(torch.ones(6, 6, dtype=W.dtype), 1), "is not symmetric"),
    (lambda W: -W, "is not positive definite"),
])
def test_bad_metrics_get_the_same_errors_as_check_metric(bad, message):
    W = bad(_metrics(2, torch.float64))
    with pytest.raises(ValueError, match=message) as ours:
        fk.metric_summary(W, 1e-6)
    with pytest.raises(ValueError, match=message) as reference:
        metrics.check_metric(W)
    assert str(ours.value).split("(")[0] == str(reference.value).split("(")[0]


def test_declines_autograd_and_the_torch_switch():
    W = _metrics(1, torch.float64)
    assert fk.metric_summary(W.clone().requires_grad_(True), 1e-6) is None
    with _kernels.torch_paths():
        assert fk.metric_summary(W, 1e-6) is None and fk.embed(W, 1e-6) is None


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_plans_agree_with_the_torch_path(dtype):
    """The compiled features/flags change a plan only by rounding; the flags are identical."""
    gen = tiny_model(perturb=0.02)
    ps = problems("WCB", "MM", 12, dtype=dtype)
    poly, info = gen.plan(ps.boundary(), ps.W, return_info=True, warn=False)
    with _kernels.torch_paths():
        ref, ref_info = gen.plan(ps.boundary(), ps.W, return_info=True, warn=False)
    tol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(poly.normalized, ref.normalized, **tol)
    torch.testing.assert_close(poly.T, ref.T, **tol)
    assert info.flags.keys() == ref_info.flags.keys()
    for k in info.flags:
        assert torch.equal(info.flags[k], ref_info.flags[k]), k


def test_compiled_inputs_equal_features_and_flags_on_out_of_distribution_problems():
    """Features to rounding (float64) and every flag identical, with each flag raised somewhere."""
    from se3gym.generator.model import features
    from se3gym.generator.plan import BOUNDARY_SLACK, _flag_tables, distribution_flags
    from se3gym.trajectory import Boundary

    gen = tiny_model(perturb=0.02)
    ps = problems("WC", "MM", 8)
    bd = ps.boundary()
    xi0 = bd.xi0.clone()
    xi0[0, :3] *= 50.0  # boundary rates far beyond the limits
    gT = bd.gT.clone()
    gT[1, :3, 3] += 40.0  # a goal far outside the training range
    W = ps.W.clone()
    W[2] = W[2] * torch.diag(torch.tensor([1e4, 1, 1, 1, 1, 1e-2], dtype=W.dtype)).sqrt() @ \
        torch.diag(torch.tensor([1e4, 1, 1, 1, 1, 1e-2], dtype=W.dtype)).sqrt()  # ill-conditioned
    W = metrics.regularize(W)
    bd = Boundary(bd.g0, gT, xi0, bd.xiT, bd.dxi0, bd.dxiT)
    z, cond = fk.metric_summary(W, gen.cfg.embed_delta)
    lo, hi, _, bounds = _flag_tables(gen, W.dtype, W.device)
    f, flags, g = fk.inputs(gen, bd, W, z, cond, lo, hi, bounds, 1.0 + BOUNDARY_SLACK)
    with _kernels.torch_paths():
        f_ref = features(bd, W, gen.cfg.embed_delta)
        flags_ref = distribution_flags(gen, bd, W, f_ref)
    torch.testing.assert_close(g, bd.relative(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(f, f_ref, rtol=1e-10, atol=1e-10)
    assert set(flags) == set(flags_ref)
    for k in flags:
        assert torch.equal(flags[k], flags_ref[k]), k
    assert bool(flags["boundary_rates"][0]) and bool(flags["relative_pose"][1]) and bool(flags["metric_condition"][2])


def test_warm_up_compiles_and_reports_its_time():
    from se3gym.generator.plan import warm_up

    gen = tiny_model()
    assert warm_up(gen) >= 0.0 and warm_up(gen) < 5.0  # the second call finds the kernels compiled
    with _kernels.torch_paths():
        assert warm_up(gen) == 0.0
