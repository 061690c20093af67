import pytest
import torch

from se3gym.generator.prior import flat_free, inverse_softplus
from se3gym.geometry import se3
from se3gym.solvers import _poly
from se3gym.trajectory import complete, pose_error
from se3gym.trajectory.jets import gauss_legendre

from _gen_helpers import problems


def _flat_energy_and_integral(poly, T):
    """int_0^1 |d^2 xi/du^2|^2 du and int_0^T xi dt; T of the batch shape."""
    T = torch.as_tensor(T, dtype=torch.float64)
    nodes, w = gauss_legendre(20, torch.float64)
    d2 = poly.twist(tau=nodes, order=2) * (T ** 2)[..., None, None]  # u-derivatives
    integral = (poly.twist(tau=nodes) * w[:, None]).sum(-2) * T[..., None]
    return ((d2 ** 2).sum(-1) * w).sum(-1), integral


@pytest.mark.parametrize("phase", ["RR", "MM"])
def test_flat_prior_is_the_constrained_minimiser(phase):
    """Meets the first-order pose condition int xi dt = log(g) exactly, and its flat energy equals
    the solvers' independent construction (orthonormal basis) and lies below perturbed candidates."""
    ps = problems("WCB", phase, 4)
    bd, T = ps.boundary(), torch.tensor([0.7, 1.5, 2.5, 4.0], dtype=torch.float64)
    c = flat_free(bd, T, 3, 12)
    poly = complete(c, bd, T, 3)
    E, integral = _flat_energy_and_integral(poly, T)
    torch.testing.assert_close(integral, se3.log(bd.relative()), rtol=1e-9, atol=1e-9)
    _, P = _poly.basis(12, 3, torch.float64)
    for i in range(4):
        z = _poly.flat_guess(bd[i], float(T[i]), 3, 12)
        Ei, _ = _flat_energy_and_integral(complete(z @ P.T, bd[i], T[i], 3), T[i])
        assert abs(float(E[i]) - float(Ei)) <= 1e-6 * float(Ei)
    # perturbations that keep the constraint (zero integral directions) raise the energy
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        d = torch.randn(c.shape, generator=gen, dtype=torch.float64) * 0.1
        poly_d = complete(c + d, bd, T, 3)
        _, int_d = _flat_energy_and_integral(poly_d, T)
        shift = (int_d - integral) / T[:, None]  # remove the integral change along the optimal direction
        poly_fix = complete(c + d - shift[..., None] * torch.as_tensor(_h(), dtype=torch.float64), bd, T, 3)
        E_d, int_fix = _flat_energy_and_integral(poly_fix, T)
        torch.testing.assert_close(int_fix, integral, rtol=1e-8, atol=1e-8)
        assert bool((E_d > E).all())


def _h():
    from se3gym.generator.prior import flat_maps

    return flat_maps(12, 3)[1]


def test_rest_to_rest_prior_is_an_exact_screw_motion():
    """Rest to rest, the prior is log(g) times a scalar profile: it reaches g exactly."""
    ps = problems("WB", "RR", 8)
    bd = ps.boundary()
    T = torch.full((8,), 2.0, dtype=torch.float64)
    poly = complete(flat_free(bd, T, 3, 12), bd, T, 3)
    assert float(pose_error(poly.end_pose(64), bd.relative(), ps.W).max()) < 1e-12


def test_float32_matches_float64():
    ps = problems("WC", "MM", 8)
    bd, T = ps.boundary(), torch.full((8,), 2.0, dtype=torch.float64)
    c64 = flat_free(bd, T, 3, 12)
    c32 = flat_free(bd.to(torch.float32), T.float(), 3, 12)
    torch.testing.assert_close(c32.double(), c64, rtol=1e-4, atol=1e-4)


def test_inverse_softplus():
    y = torch.tensor([1e-3, 0.5, 3.0, 40.0], dtype=torch.float64)
    torch.testing.assert_close(torch.nn.functional.softplus(inverse_softplus(y)), y)


def test_completion_through_the_prior_part_equals_a_second_completion():
    """Generator.coefficients reuses the prior's completed boundary part (completion is affine in
    c_f): it must equal completing ``flat guess + c`` from scratch."""
    from se3gym.generator.prior import flat_free
    from se3gym.trajectory import complete_coefficients

    from _gen_helpers import problems, tiny_model

    model = tiny_model(perturb=0.05).double()
    ps = problems("WCB", "MM", 6, seed=3)
    bd = ps.boundary()
    with torch.no_grad():
        out = model.raw(bd, ps.W)
        got = model.coefficients(out["c"], bd, out["T"], out["log_g"])
        want = complete_coefficients(flat_free(bd, out["T"], 3, 12, out["log_g"]) + out["c"], bd, out["T"], 3)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("s", [1, 2, 3])
@pytest.mark.parametrize("degree", [5, 12])
def test_boundary_part_equals_the_completion_at_zero_free_coefficients(s, degree):
    """The closed-form boundary part (one product with a constant map) is the completion of zero
    free coefficients, at any T, with gradients through T and the boundary data."""
    from se3gym.generator.prior import boundary_part
    from se3gym.trajectory import Boundary, complete_coefficients, n_free

    g = torch.Generator().manual_seed(s * 100 + degree)
    B, f64 = 7, torch.float64
    data = {k: torch.randn(B, 6, generator=g, dtype=f64) for k in ("xi0", "xiT", "dxi0", "dxiT")}
    eye = torch.eye(4, dtype=f64).expand(B, 4, 4)
    bd = Boundary(eye, se3.exp(0.5 * torch.randn(B, 6, generator=g, dtype=f64)), **data)
    T = (0.3 + 2.0 * torch.rand(B, generator=g, dtype=f64)).requires_grad_(True)
    want = complete_coefficients(torch.zeros(B, 6, n_free(degree, s), dtype=f64), bd, T, s)
    got = boundary_part(bd, T, s, degree)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    if s == 3:  # (T enters through T xi'; for s <= 2 the part does not depend on T)
        (gw,), (gg,) = torch.autograd.grad(want.square().sum(), T), torch.autograd.grad(got.square().sum(), T)
        torch.testing.assert_close(gg, gw, rtol=1e-10, atol=1e-10)
