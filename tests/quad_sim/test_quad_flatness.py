"""Differential flatness: flat outputs -> (R, Ω, Ω_dot, f, τ), checked against finite differences
and the rigid-body equations; the controller reproduces the flat inputs at zero tracking error."""
import numpy as np
import pytest

from quad_sim import GeometricController, Quadrotor, attitude_from_force, flat_to_state
from quad_sim.flatness import attitude_jet
from quad_sim.model import GRAVITY
from quad_sim.so3np import cross, vee

M, J = 0.044, np.array([3.3e-5, 3.6e-5, 5.9e-5])


def pos(t, k):
    """k-th derivative of a 3-D curve mixing frequencies (every component and derivative nonzero)."""
    t = np.asarray(t, dtype=float)
    comps = [(1.0, 1.3, 0.2), (0.7, 2.1, 1.0), (0.3, 1.7, -0.4)]
    return np.stack([a * w**k * np.sin(w * t + ph + k * np.pi / 2) for a, w, ph in comps], -1) + (
        [0.0, 0.0, 1.0] if k == 0 else 0.0)


def yaw(t, k):
    return [0.8 * np.sin(1.1 * t) + 0.3 * t, 0.88 * np.cos(1.1 * t) + 0.3, -0.968 * np.sin(1.1 * t)][k]


def state(t):
    return flat_to_state(pos(t, 2), pos(t, 3), pos(t, 4), yaw(t, 0), yaw(t, 1), yaw(t, 2), M, J)


T = np.linspace(0.0, 4.0, 41)
H = 1e-4


def test_body_rates_are_finite_differences_of_attitude():
    s, sp, sm = state(T), state(T + H), state(T - H)
    R_dot = (sp.R - sm.R) / (2 * H)
    np.testing.assert_allclose(s.omega, vee(np.swapaxes(s.R, -1, -2) @ R_dot), atol=1e-7)
    np.testing.assert_allclose(s.omega_dot, (sp.omega - sm.omega) / (2 * H), atol=3e-7)
    assert np.abs(s.omega).max() > 0.5 and np.abs(s.omega_dot).max() > 0.5  # a real test, not zeros


def test_attitude_jet_second_derivative():
    F = lambda t: M * (pos(t, 2) + [0, 0, GRAVITY])  # noqa: E731
    args = lambda t: (F(t), M * pos(t, 3), M * pos(t, 4), yaw(t, 0), yaw(t, 1), yaw(t, 2))  # noqa: E731
    R, R1, R2 = attitude_jet(*args(T))
    _, R1p, _ = attitude_jet(*args(T + H))
    _, R1m, _ = attitude_jet(*args(T - H))
    np.testing.assert_allclose(R2, (R1p - R1m) / (2 * H), atol=3e-7)
    np.testing.assert_allclose(R, attitude_from_force(F(T), yaw(T, 0)), atol=1e-15)


def test_flat_inputs_satisfy_newton_euler():
    s = state(T)
    # translational: thrust along b3 balances m (x_ddot + g e3)
    np.testing.assert_allclose(s.thrust[:, None] * s.R[:, :, 2], M * (pos(T, 2) + [0, 0, GRAVITY]), atol=1e-14)
    # rotational: τ = J Ω_dot + Ω × J Ω
    np.testing.assert_allclose(s.moment, J * s.omega_dot + cross(s.omega, J * s.omega), atol=1e-18)
    # R is a rotation and the heading vector lies in the b1-b3 plane, on the b1 side
    np.testing.assert_allclose(np.swapaxes(s.R, -1, -2) @ s.R, np.broadcast_to(np.eye(3), s.R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(s.R), 1.0, atol=1e-14)
    b1c = np.stack((np.cos(yaw(T, 0)), np.sin(yaw(T, 0)), 0 * T), -1)
    np.testing.assert_allclose(np.sum(s.R[:, :, 1] * b1c, -1), 0.0, atol=1e-15)
    assert np.all(np.sum(s.R[:, :, 0] * b1c, -1) > 0)


def test_hover_and_pure_yaw_closed_forms():
    z = np.zeros((1, 3))
    s = flat_to_state(z, z, z, np.array([0.7]), np.array([1.5]), np.array([0.4]), M, J)
    c, si = np.cos(0.7), np.sin(0.7)
    np.testing.assert_allclose(s.R[0], [[c, -si, 0], [si, c, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(s.omega[0], [0, 0, 1.5], atol=1e-15)
    np.testing.assert_allclose(s.omega_dot[0], [0, 0, 0.4], atol=1e-15)
    np.testing.assert_allclose(s.thrust[0], M * GRAVITY, rtol=1e-15)
    np.testing.assert_allclose(s.moment[0], [0, 0, J[2] * 0.4], atol=1e-20)


@pytest.mark.parametrize("ti", [0.3, 1.7, 3.1])
def test_controller_reproduces_flat_inputs_at_zero_error(ti):
    """With the state on the reference, e_x = e_v = e_R = e_Ω = 0 and the geometric law reduces to
    the flatness feed-forward: f and M equal the flat thrust and moments."""
    quad = Quadrotor.crazyflie()
    p = quad.params
    t = np.array([ti])
    s = flat_to_state(pos(t, 2), pos(t, 3), pos(t, 4), yaw(t, 0), yaw(t, 1), yaw(t, 2), p.mass, p.inertia)
    ctl = GeometricController(p)
    thrusts, sat, f, Mom, R_d, e_R, e_w = ctl.control(
        pos(t, 0)[0], pos(t, 1)[0], s.R[0], s.omega[0], pos(t, 0)[0], pos(t, 1)[0], pos(t, 2)[0],
        float(yaw(t, 0)[0]), s.omega[0], s.omega_dot[0])
    assert not sat
    np.testing.assert_allclose(R_d, s.R[0], atol=1e-15)
    np.testing.assert_allclose(e_R, 0.0, atol=1e-15)
    np.testing.assert_allclose(e_w, 0.0, atol=1e-15)
    np.testing.assert_allclose(f, s.thrust[0], rtol=1e-14)
    np.testing.assert_allclose(Mom, s.moment[0], rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(p.mixer @ thrusts, np.concatenate(([s.thrust[0]], s.moment[0])), atol=1e-15)
