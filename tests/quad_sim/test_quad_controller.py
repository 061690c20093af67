"""Geometric controller pieces: attitude error, allocation with saturation, rotor commands, config."""
import numpy as np
import pytest

from quad_sim import ControllerConfig, GeometricController, Quadrotor, attitude_error
from quad_sim.so3np import exp


@pytest.fixture(scope="module")
def ctl():
    return GeometricController(Quadrotor.crazyflie().params)


def test_attitude_error_zero_iff_equal_and_sin_theta_axis():
    rng = np.random.default_rng(0)
    R_d = exp(rng.normal(size=(20, 3)))
    np.testing.assert_array_equal(attitude_error(R_d, R_d), 0.0)  # exactly zero at R = R_d
    a = rng.normal(size=(20, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    th = rng.uniform(1e-3, 3.0, 20)
    R = R_d @ exp(a * th[:, None])
    e = attitude_error(R, R_d)
    np.testing.assert_allclose(e, np.sin(th)[:, None] * a, atol=1e-14)  # R_dᵀR = exp(θ a)
    assert np.all(np.linalg.norm(e, axis=1) > 0)
    # the definition ½ vee(R_dᵀR − RᵀR_d), written out
    A = np.swapaxes(R_d, 1, 2) @ R
    S = 0.5 * (A - np.swapaxes(A, 1, 2))
    np.testing.assert_allclose(e, np.stack((S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]), -1), atol=1e-15)


def test_allocation_inverts_mixer_when_unsaturated(ctl):
    p = ctl.params
    rng = np.random.default_rng(1)
    for _ in range(20):
        u = rng.uniform(0.05, 0.3, 4)
        w = p.mixer @ u
        thrusts, sat = ctl.allocate(w[0], w[1:])
        assert not sat
        np.testing.assert_allclose(thrusts, u, atol=1e-15)


def test_saturation_keeps_roll_pitch_and_thrust_before_yaw(ctl):
    p = ctl.params
    hi = p.thrust_max
    f = p.mass * p.gravity
    # moderate roll/pitch plus a yaw demand far beyond reach: yaw is cut, the rest kept exactly
    M = np.array([2e-3, -1.5e-3, 0.05])
    thrusts, sat = ctl.allocate(f, M)
    w = p.mixer @ thrusts
    assert sat and np.all(thrusts >= 0) and np.all(thrusts <= hi + 1e-15)
    np.testing.assert_allclose(w[:3], [f, *M[:2]], rtol=1e-12)
    assert 0 < w[3] < M[2]
    assert np.isclose(thrusts.min(), 0.0, atol=1e-15) or np.isclose(thrusts.max(), hi)  # yaw used what was left
    # roll/pitch too large for any thrust: direction kept, spread fills the whole range
    M = np.array([0.05, 0.02, 0.0])
    thrusts, sat = ctl.allocate(f, M)
    w = p.mixer @ thrusts
    assert sat
    np.testing.assert_allclose(thrusts.max() - thrusts.min(), hi, rtol=1e-12)
    np.testing.assert_allclose(w[1] / w[2], M[0] / M[1], rtol=1e-12)
    # high collective thrust with roll: collective gives way, roll/pitch kept
    thrusts, sat = ctl.allocate(4 * hi, np.array([3e-3, 0.0, 0.0]))
    w = p.mixer @ thrusts
    assert sat and w[0] < 4 * hi
    np.testing.assert_allclose(w[1:], [3e-3, 0, 0], atol=1e-15)


def test_rotor_commands_lead_and_clip():
    p = Quadrotor.crazyflie().params
    w_meas = np.full(4, p.hover_omega)
    thrusts = np.full(4, p.k_f * 1700.0**2)
    lead = GeometricController(p, ControllerConfig(motor_tau_eff=0.01)).rotor_commands(thrusts, w_meas)
    np.testing.assert_allclose(lead, p.hover_omega + 5.0 * (1700.0 - p.hover_omega))
    plain = GeometricController(p, ControllerConfig(motor_tau_eff=None)).rotor_commands(thrusts, w_meas)
    np.testing.assert_allclose(plain, 1700.0)
    big = GeometricController(p).rotor_commands(np.full(4, p.thrust_max), np.zeros(4))
    np.testing.assert_array_equal(big, p.omega_max)


def test_config_validation():
    cfg = ControllerConfig(k_x=2.0)
    assert cfg.k_x == (2.0, 2.0, 2.0)
    for bad in (dict(k_x=-1.0), dict(k_R=(1.0, np.nan, 1.0)), dict(motor_tau_eff=0.0), dict(max_tilt=2.0),
                dict(max_feedback_accel=-1.0)):
        with pytest.raises(ValueError):
            ControllerConfig(**bad)
    with pytest.raises(Exception):
        cfg.k_x = (1.0, 1.0, 1.0)  # frozen


def test_bounded_feedback_and_tilt(ctl):
    """A 5 m position error asks for at most max_feedback_accel, hence a bounded tilt."""
    p, cfg = ctl.params, ctl.config
    z = np.zeros(3)
    _, _, f, _, R_d, _, _ = ctl.control(np.array([5.0, 0, 1]), z, np.eye(3), z, np.array([0, 0, 1.0]), z, z, 0.0, z, z)
    tilt = np.arccos(R_d[2, 2])
    np.testing.assert_allclose(np.tan(tilt), cfg.max_feedback_accel / p.gravity, rtol=1e-12)
