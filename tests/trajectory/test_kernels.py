"""The compiled kernels (se3gym.trajectory._kernels) against the torch reference, to rounding."""
import math

import numpy as np
import pytest
import torch

from se3gym.geometry import se3
from se3gym.trajectory import TwistPolynomial, _kernels, integrate

pytestmark = pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba not installed")


@pytest.fixture
def torch_only():
    """Run the body on the torch paths (the reference), restoring the kernels afterwards."""
    with _kernels.torch_paths():
        yield


def _twists(n: int, seed: int = 0) -> torch.Tensor:
    """Twists whose angles cover both sides of every series switch point, and the range to pi."""
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = torch.cat((torch.logspace(-8, 0.49, n - 8, dtype=torch.float64),
                       math.pi - torch.logspace(-7, -1, 8, dtype=torch.float64)))
    v = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return torch.cat((angle[:, None] * axis, v), -1)


def test_exp_log_and_left_jacobian_match_torch():
    xi = _twists(64)
    g = np.zeros((4, 4))
    out = np.empty(6)
    J = np.empty((6, 6))
    scratch = np.empty((8, 3, 3))
    ref_g, ref_J = se3.exp(xi), se3.left_jacobian(xi)
    for k in range(len(xi)):
        _kernels.exp_into(*xi[k].tolist(), g)
        g[3] = (0.0, 0.0, 0.0, 1.0)
        np.testing.assert_allclose(g, ref_g[k].numpy(), rtol=0, atol=1e-14)
        _kernels.log_into(ref_g[k].numpy(), out)
        torch.testing.assert_close(torch.from_numpy(out), se3.log(ref_g[k]), rtol=1e-11, atol=1e-11)
        _kernels.left_jacobian_into(xi[k].numpy(), J, scratch)
        np.testing.assert_allclose(J, ref_J[k].numpy(), rtol=1e-12, atol=1e-12)
    assert float(xi[:, :3].norm(dim=-1).max()) > math.pi - 1e-6  # the near-pi branch of the log ran


def test_solve_matches_numpy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    B = rng.normal(size=(6, 3))
    want = np.linalg.solve(A, B)
    A1, B1 = A.copy(), B.copy()
    _kernels.solve_into(A1, B1)
    np.testing.assert_allclose(B1, want, rtol=1e-11, atol=1e-12)


def _polys(B: int, dtype=torch.float64, seed: int = 0) -> TwistPolynomial:
    g = torch.Generator().manual_seed(seed)
    a = 0.6 * torch.randn(B, 6, 13, generator=g, dtype=torch.float64)
    T = 0.5 + 3.0 * torch.rand(B, generator=g, dtype=torch.float64)
    return TwistPolynomial.from_normalized(a.to(dtype), T.to(dtype))


@pytest.mark.parametrize("every", [1, 4, 64])
def test_sweep_matches_torch_planes(every, torch_only):
    poly = _polys(40)
    R, d = integrate.pose_planes(poly, 64, every=every)  # the torch planes (kernels off)
    ref = se3.assemble_planes(R, d).movedim(0, -3)
    G = integrate._compiled_grid(poly, 64, every)  # the kernel, called directly
    torch.testing.assert_close(G, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_poses_and_end_pose_route_through_the_kernel(dtype):
    poly = _polys(70, dtype)  # > 64 problems: split over threads
    g0 = se3.exp(0.3 * torch.randn(70, 6, dtype=torch.float64)).to(dtype)
    P, E = poly.poses(32, g0=g0), poly.end_pose(32, g0=g0)
    with _kernels.torch_paths():
        P_ref, E_ref = poly.poses(32, g0=g0), poly.end_pose(32, g0=g0)
    assert P.dtype == dtype and P.shape == (70, 33, 4, 4) and E.shape == (70, 4, 4)
    tol = 1e-12 if dtype == torch.float64 else 2e-5  # float32: the torch path rounds every step
    torch.testing.assert_close(P, P_ref, rtol=0, atol=tol)
    torch.testing.assert_close(E, E_ref, rtol=0, atol=tol)
    torch.testing.assert_close(E, P[:, -1], rtol=0, atol=tol)


def test_gradients_keep_the_torch_path():
    """Under autograd the sweep is the differentiable torch one (the kernel has no gradient)."""
    poly = _polys(3)
    a = poly.normalized.clone().requires_grad_(True)
    end = TwistPolynomial.from_normalized(a, poly.T).end_pose(16)
    end[..., :3, 3].sum().backward()
    assert a.grad is not None and bool(torch.isfinite(a.grad).all()) and float(a.grad.abs().max()) > 0


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_run_covers_every_problem_once(threads):
    poly = _polys(200, seed=3)
    a = poly.normalized.contiguous().numpy()
    T = poly.T.contiguous().numpy()
    VT = integrate._node_powers_T(13, 8)
    G = np.full((200, 2, 4, 4), np.nan)
    _kernels.run(_kernels.poses_kernel, 200, a, T, VT, 8, G, threads=threads)
    G1 = np.empty_like(G)
    _kernels.poses_kernel(a, T, VT, 8, G1, 0, 200)
    np.testing.assert_array_equal(G, G1)


def test_switch_reports_state():
    old = _kernels.set_enabled(False)
    try:
        assert not _kernels.enabled()
        assert _kernels.set_enabled(True) is False and _kernels.enabled()
    finally:
        _kernels.set_enabled(old)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_log_poses_matches_torch_and_declines_autograd(dtype):
    g = se3.exp(_twists(40)).to(dtype).reshape(4, 10, 4, 4)
    with _kernels.use_backend("compiled"):  # (also where SE3GYM_KERNELS=torch chose the torch paths)
        out = _kernels.log_poses(g)
        assert out.shape == (4, 10, 6) and out.dtype == dtype
        ref = se3.log(g.double(), check=False).to(dtype)
        tol = 1e-11 if dtype == torch.float64 else 1e-5
        torch.testing.assert_close(out, ref, rtol=tol, atol=tol)
        assert _kernels.log_poses(g.clone().requires_grad_(True)) is None  # autograd: the torch log
    with _kernels.torch_paths():
        assert _kernels.log_poses(g) is None


def test_backend_choice_is_explicit_and_scoped():
    """``use_backend`` chooses for the block and this thread only; bad names are refused."""
    import threading

    default = _kernels.backend()
    seen = {}
    with _kernels.use_backend("torch"):
        assert _kernels.backend() == "torch" and not _kernels.enabled()
        t = threading.Thread(target=lambda: seen.update(other=_kernels.backend()))
        t.start()
        t.join()
        with _kernels.use_backend("compiled"):
            assert _kernels.backend() == ("compiled" if _kernels.AVAILABLE else "torch")
        assert _kernels.backend() == "torch"
    assert _kernels.backend() == default and seen["other"] == default  # another thread keeps its own
    with pytest.raises(ValueError, match="backend must be one of"):
        with _kernels.use_backend("cuda"):
            pass


def test_forward_mode_derivatives_go_through_the_torch_paths():
    """A forward-mode Jacobian of the end pose (dual tensors, which the compiled sweep cannot carry)
    equals the reverse-mode one: the kernels decline dual tensors as they decline autograd."""
    from torch.autograd.functional import jacobian

    a = torch.randn(6, 5, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 0.5
    T = torch.tensor(1.3, dtype=torch.float64)
    f = lambda x: TwistPolynomial.from_normalized(x, T).end_pose(8)  # noqa: E731
    with _kernels.use_backend("compiled"):
        fwd = jacobian(f, a, strategy="forward-mode", vectorize=True)
        rev = jacobian(f, a)
        import torch.autograd.forward_ad as fwad

        with fwad.dual_level():
            g = f(fwad.make_dual(a, torch.ones_like(a)))
            assert fwad.unpack_dual(g).tangent is not None
    assert float(rev.abs().max()) > 0.1
    torch.testing.assert_close(fwd, rev, rtol=1e-10, atol=1e-12)
