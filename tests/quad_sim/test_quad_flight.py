"""Flying: hover, step, figure-eight, fast circle, start state, disturbances, crashes, motor lag."""
import numpy as np
import pytest

from quad_sim import ControllerConfig, Disturbance, FlatReference, GeometricController, Quadrotor, fly
from quad_sim import reference as refs
from quad_sim.flatness import flat_to_state


@pytest.fixture(scope="module")
def quad():
    return Quadrotor.crazyflie()


@pytest.fixture(scope="module")
def fig8_log(quad):
    return fly(refs.figure_eight(T=6.0), quad)


def line(z0, vz, T):
    """Straight vertical line z = z0 + vz t at x = y = 0."""
    def pos(t, k):
        z = [z0 + vz * t, vz + 0 * t][k] if k < 2 else 0 * t
        return np.stack((0 * t, 0 * t, z), -1)
    return FlatReference.from_callables(np.linspace(0, T, int(T * 100) + 1), pos)


def test_hover_holds_within_1mm_over_5s(quad):
    log = fly(refs.hover((0.3, -0.2, 1.0), T=5.0, yaw=0.5), quad)
    assert not log.crashed and log.duration == pytest.approx(5.0)
    assert log.max_position_error < 1e-9  # started in exact trim: nothing moves
    noisy = Disturbance(position_noise=5e-4, velocity_noise=5e-3, attitude_noise=1e-3, rate_noise=5e-3, seed=3)
    log = fly(refs.hover((0.3, -0.2, 1.0), T=5.0, yaw=0.5), quad, disturbance=noisy)
    assert 1e-5 < log.max_position_error < 1e-3  # noise moves it, the controller holds it within 1 mm


def test_step_settles_without_crash(quad):
    log = fly(refs.step(delta=(0.5, 0.0, 0.0), t_step=0.5, T=3.0), quad)
    assert not log.crashed
    settled = log.t >= 0.5 + 1.2  # within 1 cm 1.2 s after the step (measured: 0.61 s)
    assert log.position_error_norm[settled].max() < 0.01
    assert log.position[:, 0].max() < 0.52  # overshoot < 2 cm
    assert np.abs(log.position[:, 2] - 1.0).max() < 0.02  # altitude held within 2 cm
    assert 0 < log.saturation_share < 0.05  # the step saturates the rotors briefly


def test_figure_eight_with_yaw_is_tracked(fig8_log):
    log = fig8_log
    assert not log.crashed
    assert log.rms_position_error <= 0.02  # the brief's bound; measured ~0.2 mm
    assert log.rms_position_error <= 1e-3
    assert log.max_position_error <= 2e-3
    assert np.degrees(log.attitude_error.max()) < 0.05
    heading = np.arctan2(log.rotation[:, 1, 0], log.rotation[:, 0, 0])
    assert np.abs(log.ref_yaw).max() > 0.7  # the reference really yaws (±45°)
    assert np.abs(np.angle(np.exp(1j * (heading - log.ref_yaw)))).max() < 0.03


def test_fast_circle(quad):
    log = fly(refs.circle(radius=1.0, period=1.5, laps=1.0), quad)
    assert not log.crashed
    assert log.rms_position_error < 0.01
    assert np.degrees(np.arccos(log.rotation[:, 2, 2])).max() > 55  # it really banks (~61°)


def test_starts_at_reference_state(quad, fig8_log):
    ref = refs.figure_eight(T=6.0)
    s = flat_to_state(ref.x_ddot[:1], ref.x_dddot[:1], ref.x_ddddot[:1], ref.yaw[:1], ref.yaw_dot[:1],
                      ref.yaw_ddot[:1], quad.params.mass, quad.params.inertia)
    log = fig8_log
    np.testing.assert_allclose(log.position[0], ref.x[0], atol=1e-15)
    np.testing.assert_allclose(log.velocity[0], ref.x_dot[0], atol=1e-15)
    np.testing.assert_allclose(log.rotation[0], s.R[0], atol=1e-14)
    np.testing.assert_allclose(log.body_rates[0], s.omega[0], atol=1e-14)
    u = quad.params.k_f * log.rotor_speed[0] ** 2
    np.testing.assert_allclose(quad.params.mixer @ u, np.concatenate((s.thrust, s.moment[0])), atol=1e-12)
    assert np.all(log.rotor_speed <= quad.params.omega_max) and np.all(log.rotor_speed >= 0)
    np.testing.assert_allclose(log.t[1] - log.t[0], 0.002)
    xi = log.twist
    np.testing.assert_allclose(xi[:, 3:], np.einsum("kji,kj->ki", log.rotation, log.velocity))


def test_wind_and_mass_mismatch_shift_the_hover_by_the_gain(quad):
    k_x = ControllerConfig().k_x[0]
    wind = (0.03, -0.02, 0.0)
    log = fly(refs.hover(T=5.0), quad, disturbance=Disturbance(wind_force=wind))
    np.testing.assert_allclose(log.position_error[-1], np.array(wind) / k_x, atol=1e-6)  # F_wind = k_x e_x
    log = fly(refs.hover(T=5.0), quad, disturbance=Disturbance(mass_scale=1.2))
    p = quad.params
    np.testing.assert_allclose(log.position_error[-1], [0, 0, -0.2 * p.mass * p.gravity / k_x], atol=1e-6)


def test_inertia_mismatch_changes_the_flight_but_tracks(quad, fig8_log):
    log = fly(refs.figure_eight(T=6.0), quad, disturbance=Disturbance(inertia_scale=(1.5, 1.5, 1.2)))
    assert not log.crashed and log.rms_position_error < 0.02
    assert log.rms_attitude_error > 3 * fig8_log.rms_attitude_error


def test_sensor_noise_is_seeded(quad):
    ref = refs.hover(T=1.0)
    d = Disturbance(position_noise=1e-3, velocity_noise=1e-2, attitude_noise=2e-3, rate_noise=1e-2, seed=7)
    a, b = fly(ref, quad, disturbance=d), fly(ref, quad, disturbance=d)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.rotor_speed, b.rotor_speed)
    c = fly(ref, quad, disturbance=Disturbance(position_noise=1e-3, velocity_noise=1e-2, attitude_noise=2e-3,
                                               rate_noise=1e-2, seed=8))
    assert np.abs(a.position - c.position).max() > 1e-6
    assert np.abs(a.position - ref.x[0]).max() > 1e-6  # noise has an effect at all


def test_crash_through_the_floor(quad):
    log = fly(line(1.0, -0.5, 3.0), quad)
    assert log.crashed and log.crash_reason == "ground contact"
    assert 1.8 < log.crash_time < 2.1 and log.t[-1] == log.crash_time  # ends at contact
    assert log.position[-1, 2] < 0.02


def test_below_the_floor_when_contact_misses(quad):
    """A floor that does not collide (as in tunnelling at speed): the depth check still ends it."""
    ghost = quad.with_params()
    ghost.model.geom_contype[ghost.floor_geom_id] = ghost.model.geom_conaffinity[ghost.floor_geom_id] = 0
    log = fly(line(0.5, -1.0, 1.5), ghost)
    assert log.crashed and log.crash_reason == "below the floor"
    assert log.position[-1, 2] < -0.05 <= log.position[-2, 2]


def test_takeoff_from_the_ground_is_not_a_crash(quad):
    z0 = 0.011  # resting on the floor (collision box half-height 0.012 m)
    ref = FlatReference.concatenate([refs.hover((0, 0, z0), T=0.5), refs.min_jerk((0, 0, z0), (0, 0, 1.0), T=2.0)])
    log = fly(ref, quad)
    assert not log.crashed
    assert abs(log.position[-1, 2] - 1.0) < 0.01


def test_huge_disturbance_diverges_cleanly(quad):
    log = fly(refs.hover(T=2.0), quad, disturbance=Disturbance(wind_force=(5.0, 0.0, 0.0)))
    assert log.crashed and log.crash_reason.startswith("divergence")
    assert log.max_position_error > 1.0 and log.crash_time < 0.5


def test_unstable_simulation_and_nan_end_the_flight(quad, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warning to ./MUJOCO_LOG.TXT
    log = fly(refs.hover(T=1.0), quad, disturbance=Disturbance(wind_torque=(1e30, 0.0, 0.0)))
    assert log.crashed and log.crash_reason.startswith("simulation unstable")

    class NaNAfter(GeometricController):
        """Commands NaN rotor thrusts from 0.1 s on (a controller bug)."""
        calls = 0

        def control(self, *args):
            out = super().control(*args)
            NaNAfter.calls += 1
            return (np.full(4, np.nan) if NaNAfter.calls > 50 else out[0],) + out[1:]

    log = fly(refs.hover(T=1.0), quad, NaNAfter(quad.params))
    assert log.crashed and log.crash_reason == "non-finite rotor command"
    assert np.all(np.isfinite(log.rotor_speed)) and len(log) == 51


def test_motor_lag_needs_the_compensation(quad):
    """τ = 50 ms: with the default (30 rad/s attitude) gains the uncompensated motors oscillate with
    growing amplitude (crash within one lap); gains cut ~3x for the lag fly without compensation."""
    ref = refs.figure_eight(T=6.0)
    log = fly(ref, quad, GeometricController(quad.params, ControllerConfig(motor_tau_eff=None)))
    assert log.crashed and np.degrees(log.rms_attitude_error) > 10
    slow = ControllerConfig(motor_tau_eff=None, k_x=0.4, k_v=0.25, k_R=3e-3, k_omega=4e-4)
    log = fly(ref, quad, GeometricController(quad.params, slow))
    assert not log.crashed and log.rms_position_error < 0.02


def test_fly_validates_its_arguments(quad):
    ref = refs.hover(T=1.0)
    with pytest.raises(ValueError, match="500 Hz"):
        fly(ref, quad, dt_control=0.004)
    with pytest.raises(ValueError, match="multiple"):
        fly(ref, quad, dt_control=0.0015)
    with pytest.raises(ValueError, match="FlatReference"):
        fly({"t": [0, 1]}, quad)
    fall = FlatReference.from_callables(np.linspace(0, 1, 11), lambda t, k: np.stack(
        (0 * t, 0 * t, [1 - 4.905 * t**2, -9.81 * t, -9.81 + 0 * t, 0 * t, 0 * t][k]), -1))
    with pytest.raises(ValueError, match="singular"):
        fly(fall, quad)  # free fall: no thrust direction
    log = fly(ref, quad, dt_control=0.001)
    assert len(log) == 1001 and not log.crashed
    s = log.summary()
    assert s["crashed"] is False and s["samples"] == 1001 and 0 <= s["saturation_share"] <= 1


def test_settling_time_matches_the_error_trace(quad):
    log = fly(refs.step(delta=(0.5, 0.0, 0.0), t_step=0.5, T=3.0), quad)
    ts = log.settling_time(0.01, after=0.5)
    assert 0.3 < ts < 1.2
    late = log.t >= 0.5 + ts
    assert log.position_error_norm[late].max() <= 0.01
    assert log.position_error_norm[log.t >= 0.5 + ts - 0.01].max() > 0.01  # one sample earlier: outside
    assert log.settling_time(1e-12, after=0.5) == float("inf")
    assert fly(refs.hover(T=1.0), quad).settling_time(0.01) == 0.0
