"""SE(3) trajectory (TwistPolynomial from g0) -> flat reference: closed forms, finite differences,
pose integration, heading, and a flight along it."""
import numpy as np
import pytest
import torch

from quad_sim import Quadrotor, fly, reference_from_twist
from quad_sim.so3np import cross, exp
from se3gym.trajectory import TwistPolynomial


def gentle_poly(dtype=torch.float64, T=3.0):
    """Degree-5 body twist: forward ~0.5 m/s with a slow turn, small roll/pitch rates."""
    g = torch.Generator().manual_seed(5)
    a = 0.1 * torch.randn(6, 6, generator=g, dtype=torch.float64)
    a[:, 0] += torch.tensor([0.0, 0.0, 0.4, 0.5, 0.1, 0.05], dtype=torch.float64)
    return TwistPolynomial.from_normalized(a.to(dtype), T)


G0 = np.eye(4)
G0[:3, :3] = exp(np.array([0.0, 0.0, 0.8]))
G0[:3, 3] = [0.5, -0.3, 1.0]


@pytest.fixture(scope="module")
def ref():
    return reference_from_twist(gentle_poly(), G0, 1e-3)


def test_closed_forms_of_the_recursion(ref):
    """d_ddot = R (v_dot + ω × v), d_dddot = R (v_ddot + ω_dot × v + 2 ω × v_dot + ω × (ω × v))."""
    poly = gentle_poly()
    t = torch.tensor(ref.t, dtype=torch.float64)
    xi = [poly.twist(t, order=k).numpy() for k in range(3)]
    w, v = [x[:, :3] for x in xi], [x[:, 3:] for x in xi]
    R = G0[:3, :3] @ poly.poses(len(ref) - 1).numpy()[:, :3, :3]
    Rv = lambda u: np.einsum("nij,nj->ni", R, u)  # noqa: E731
    np.testing.assert_allclose(ref.x_dot, Rv(v[0]), atol=1e-14)
    np.testing.assert_allclose(ref.x_ddot, Rv(v[1] + cross(w[0], v[0])), atol=1e-14)
    u2 = v[2] + cross(w[1], v[0]) + 2 * cross(w[0], v[1]) + cross(w[0], cross(w[0], v[0]))
    np.testing.assert_allclose(ref.x_dddot, Rv(u2), atol=1e-13)


def test_derivatives_are_finite_differences_of_the_integrated_poses(ref):
    h = ref.t[1] - ref.t[0]
    chain = ("x", "x_dot", "x_ddot", "x_dddot", "x_ddddot")
    for lo, hi in zip(chain[:-1], chain[1:]):
        fd = (getattr(ref, lo)[2:] - getattr(ref, lo)[:-2]) / (2 * h)
        scale = np.abs(getattr(ref, hi)).max()
        assert scale > 0.05, hi  # nothing trivially zero
        np.testing.assert_allclose(fd, getattr(ref, hi)[1:-1], atol=2e-5 * max(scale, 1.0), err_msg=hi)
    for lo, hi in (("yaw", "yaw_dot"), ("yaw_dot", "yaw_ddot")):
        fd = (getattr(ref, lo)[2:] - getattr(ref, lo)[:-2]) / (2 * h)
        np.testing.assert_allclose(fd, getattr(ref, hi)[1:-1], atol=2e-5, err_msg=hi)


def test_start_pose_and_heading(ref):
    np.testing.assert_allclose(ref.x[0], G0[:3, 3], atol=1e-15)
    assert ref.yaw[0] == pytest.approx(0.8, abs=1e-14)  # heading of g0's body x axis
    poly = gentle_poly()
    g_end = G0 @ poly.poses(len(ref) - 1).numpy()[-1]
    np.testing.assert_allclose(ref.x[-1], g_end[:3, 3], atol=1e-14)
    b1 = g_end[:3, 0]
    assert np.angle(np.exp(1j * (ref.yaw[-1] - np.arctan2(b1[1], b1[0])))) == pytest.approx(0, abs=1e-12)
    assert abs(ref.t[-1] - 3.0) < 1e-12 and len(ref) == 3001


def test_float32_polynomial_and_validation():
    r32 = reference_from_twist(gentle_poly(torch.float32), G0, 1e-2)
    r64 = reference_from_twist(gentle_poly(torch.float64), G0, 1e-2)
    np.testing.assert_allclose(r32.x, r64.x, atol=1e-5)
    np.testing.assert_allclose(r32.x_ddddot, r64.x_ddddot, atol=1e-3)
    a = torch.zeros(2, 6, 4, dtype=torch.float64)
    with pytest.raises(ValueError, match="unbatched"):
        reference_from_twist(TwistPolynomial.from_normalized(a, 1.0), G0, 0.01)
    with pytest.raises(ValueError, match="g0"):
        reference_from_twist(gentle_poly(), np.eye(3), 0.01)


def test_fly_along_a_twist_polynomial(ref):
    log = fly(ref, Quadrotor.crazyflie())
    assert not log.crashed
    assert log.rms_position_error < 1e-3  # brief: <= 2 cm; measured ~0.04 mm
