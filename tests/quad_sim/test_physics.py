"""Flight physics: the aerodynamic terms by hand against the simulator's applied wrench, their
scaling, exact hover in still air, Dryden turbulence against its spectrum, gusts, seeded wind,
latency, domain randomisation, and the presets."""
import json
import math

import numpy as np
import pytest
from scipy.signal import welch

import quad_sim
from quad_sim.physics import Aero, Gusts, Randomization, Turbulence, Wind, WindProcess, aero_wrench, dryden_psd
from quad_sim.reference import figure_eight, hover

QUAD = quad_sim.Quadrotor.crazyflie()
XY = np.asarray(QUAD.params.rotor_xy)


def _rot(rpy):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", rpy).as_matrix()


def _by_hand(a: Aero, R, v, omega, wind, W):
    """The module's formulas written out rotor by rotor."""
    v_b = R.T @ (v - wind)
    F, M = np.zeros(3), np.zeros(3)
    for i in range(4):
        r = np.array([XY[i, 0], XY[i, 1], 0.0])
        vi = v_b + np.cross(omega, r)
        Fi = -W[i] * np.array([a.k_d * vi[0], a.k_d * vi[1], a.k_z * vi[2]])
        Fi[2] += a.k_h * (vi[0] ** 2 + vi[1] ** 2)
        F += Fi
        M += np.cross(r, Fi)
    F -= np.array(a.c_D) * np.linalg.norm(v_b) * v_b
    return F, M


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_aero_terms_by_hand_equal_the_applied_wrench(seed):
    """Open loop: put the vehicle in a moving, rotating state in a steady wind, command rotor speeds,
    and read back the external wrench the simulator applied; it is the hand-computed one."""
    rng = np.random.default_rng(seed)
    a = Aero()
    dist = quad_sim.Disturbance(aero=a, wind=Wind(mean=tuple(rng.uniform(-2, 2, 3))))
    sim = quad_sim.Simulator(QUAD, disturbance=dist)
    R, v, omega = _rot(rng.uniform(-0.5, 0.5, 3)), rng.uniform(-3, 3, 3), rng.uniform(-4, 4, 3)
    W = rng.uniform(1200, 2400, 4)
    sim.reset([0, 0, 1.0], R, v, omega, rotor_speeds=W, rng=np.random.default_rng(seed))
    out = sim.open_loop(np.tile(W, (1, 1)))
    F_b, M_b = _by_hand(a, R, v, omega, out["wind"][0], W)
    np.testing.assert_allclose(out["force"][0], R @ F_b, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out["torque"][0], R @ M_b, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out["wind"][0], dist.wind.mean)
    assert np.linalg.norm(out["force"][0]) > 1e-3  # the terms are not negligible at these speeds


def test_drag_scales_with_rotor_speed_and_airspeed():
    rot = Aero(k_h=0.0, c_D=0.0)  # rotor drag alone: linear in Omega and in the airspeed
    R, v = np.eye(3), np.array([1.0, -0.5, 0.3])
    F1, _ = aero_wrench(rot, R, v, np.zeros(3), np.zeros(3), np.full(4, 1500.0), XY)
    F2, _ = aero_wrench(rot, R, v, np.zeros(3), np.zeros(3), np.full(4, 3000.0), XY)
    F3, _ = aero_wrench(rot, R, 2 * v, np.zeros(3), np.zeros(3), np.full(4, 1500.0), XY)
    np.testing.assert_allclose(F2, 2 * F1, rtol=1e-12)
    np.testing.assert_allclose(F3, 2 * F1, rtol=1e-12)
    np.testing.assert_allclose(F1, -4 * 1500.0 * np.array([rot.k_d, rot.k_d, rot.k_z]) * v, rtol=1e-12)
    quad = Aero(k_d=0.0, k_z=0.0)  # lift and frame drag: quadratic in the airspeed
    G1, _ = aero_wrench(quad, R, v, np.zeros(3), np.zeros(3), np.full(4, 1500.0), XY)
    G3, _ = aero_wrench(quad, R, 2 * v, np.zeros(3), np.zeros(3), np.full(4, 1500.0), XY)
    np.testing.assert_allclose(G3, 4 * G1, rtol=1e-12)
    # moving air over a still vehicle is the same as the vehicle moving through still air
    H, _ = aero_wrench(Aero(), R, np.zeros(3), np.zeros(3), -v, np.full(4, 1500.0), XY)
    K, _ = aero_wrench(Aero(), R, v, np.zeros(3), np.zeros(3), np.full(4, 1500.0), XY)
    np.testing.assert_allclose(H, K, rtol=1e-12)


def test_hover_in_still_air_with_drag_stays_exact():
    dist = quad_sim.Disturbance(aero=Aero())
    log = quad_sim.fly(hover(T=3.0), QUAD, disturbance=dist)
    assert log.max_position_error < 1e-12 and not log.crashed
    assert np.abs(log.aero_force).max() < 1e-12


def test_dryden_spectrum_matches_the_model():
    """A long seeded record of each axis against the one-sided Dryden spectrum (Welch estimate)."""
    tb = Turbulence(sigma=(0.5, 0.4, 0.3), length=(3.0, 2.0, 1.0), airspeed=1.5)
    dt = 0.02
    proc = WindProcess(Wind(turbulence=tb), dt, np.random.default_rng(0))
    x = proc.sample(200_000)
    for axis in range(3):
        f, P = welch(x[:, axis], fs=1 / dt, nperseg=4096)
        w = 2 * math.pi * f
        band = (w > 0.2) & (w < 10.0)
        model = dryden_psd(w[band], tb.sigma[axis], tb.length[axis], tb.airspeed, axis)
        ratio = (P[band] / (2 * math.pi)) / model  # Welch: per Hz; the model: per rad/s
        assert 0.85 < float(np.median(ratio)) < 1.15, (axis, np.median(ratio))
        assert float(np.std(x[:, axis])) == pytest.approx(tb.sigma[axis], rel=0.08)
    # the model integrates to sigma^2 (the form's normalisation)
    w = np.linspace(0, 2000, 2_000_001)
    for axis in range(3):
        area = np.trapezoid(dryden_psd(w, 0.5, 3.0, 1.5, axis), w)
        assert area == pytest.approx(0.25, rel=2e-2)


def test_wind_follows_its_generator_and_continues_across_flights():
    wind = Wind(mean=(1.0, 0.0, 0.0), turbulence=Turbulence(), gusts=Gusts(rate=2.0))
    a = WindProcess(wind, 0.002, np.random.default_rng(4)).sample(3000)
    b = WindProcess(wind, 0.002, np.random.default_rng(4)).sample(3000)
    c = WindProcess(wind, 0.002, np.random.default_rng(5)).sample(3000)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    p = WindProcess(wind, 0.002, np.random.default_rng(4))
    np.testing.assert_allclose(np.vstack([p.sample(1000), p.sample(2000)]), a, rtol=0, atol=1e-12)  # any chunks
    g = WindProcess(Wind(gusts=Gusts(rate=1.0, amplitude=(1.0, 1.0), duration=(1.0, 1.0))), 0.01,
                    np.random.default_rng(0)).sample(6000)
    speed = np.linalg.norm(g[:, :2], axis=1)
    assert 0.5 < speed.max() <= 3.0 and (speed > 0).mean() > 0.2  # gusts come (overlapping ones add up)


def test_turbulent_flights_follow_the_seed():
    dist = quad_sim.preset("realistic")
    ref = figure_eight(T=2.0)
    a = quad_sim.fly(ref, QUAD, disturbance=dist, rng=np.random.default_rng(1))
    b = quad_sim.fly(ref, QUAD, disturbance=dist, rng=np.random.default_rng(1))
    c = quad_sim.fly(ref, QUAD, disturbance=dist, rng=np.random.default_rng(2))
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.wind, b.wind)
    assert not np.array_equal(a.position, c.position) and not np.array_equal(a.wind, c.wind)
    assert a.wind.shape == (len(a), 3) and a.aero_force.shape == (len(a), 3)


def test_latency_delays_the_measurements_by_whole_control_periods():
    """Hover reference, started spinning: with n periods of latency the controller's rate error at
    step k is the true body rate of step k - n (and the first measurement until then)."""
    ref = hover(T=0.2)
    for n in (0, 3, 7):
        sim = quad_sim.Simulator(QUAD, disturbance=quad_sim.Disturbance(latency_steps=n))
        sim.reset([0, 0, 1.0], np.eye(3), np.zeros(3), np.array([0.4, -0.3, 0.2]))
        log = sim.fly(ref)
        delayed = np.vstack([np.repeat(log.body_rates[:1], n, 0), log.body_rates[: len(log) - n]])
        np.testing.assert_allclose(log.e_omega, delayed, rtol=0, atol=1e-12)
        assert np.abs(log.body_rates[-1]).max() < np.abs(log.body_rates[0]).max()  # and it still recovers


def test_randomization_draws_follow_the_seed_and_reach_the_model():
    dist = quad_sim.Disturbance(randomize=Randomization(mass=0.2, inertia=0.2, wind=1.0))
    sim = quad_sim.Simulator(QUAD, disturbance=dist)
    masses = []
    for seed in (0, 0, 1):
        sim.reset([0, 0, 1], np.eye(3), np.zeros(3), np.zeros(3), rng=np.random.default_rng(seed))
        m = float(sim.model.body_mass[sim.sim.body_id])
        assert m == pytest.approx(QUAD.params.mass * sim.draw["mass"]) and 0.8 <= sim.draw["mass"] <= 1.2
        masses.append(m)
        st = sim.state()  # the hover speeds are those of the drawn vehicle
        assert 4 * QUAD.params.k_f * sim.draw["thrust"] * st.rotor_speeds[0] ** 2 == pytest.approx(m * 9.81)
    assert masses[0] == masses[1] != masses[2]
    assert QUAD.model.body_mass[QUAD.body_id] == QUAD.params.mass  # the shared model is untouched


def test_presets_and_their_controllers():
    assert quad_sim.PRESETS == ("ideal", "realistic", "windy")
    assert quad_sim.preset("ideal") == quad_sim.Disturbance()
    r = quad_sim.preset("realistic")
    assert r.aero is not None and r.latency_steps == 5 and r.randomize is not None and r.wind.gusts is None
    w = quad_sim.preset("windy", seed=3)
    assert w.seed == 3 and w.wind.gusts is not None and w.randomize.wind > 0
    with pytest.raises(ValueError, match="unknown physics preset 'stormy'"):
        quad_sim.preset("stormy")
    assert quad_sim.controller_config("ideal") == quad_sim.ControllerConfig()
    assert quad_sim.controller_config("realistic").drag_compensation is not None
    with pytest.raises(ValueError, match="Disturbance.latency_steps"):
        quad_sim.Disturbance(latency_steps=-1)
    with pytest.raises(ValueError, match="Disturbance.aero must be"):
        quad_sim.Disturbance(aero="lots")


def test_integral_action_and_drag_feed_forward_pay_under_realistic():
    """The controller options the realistic world needs, measured: integral action takes out the
    parameter errors' offset, and drag feed-forward the rotor drag at speed."""
    ref = figure_eight(T=8.0)
    rms = {}
    for name, cfg in (("pd", quad_sim.ControllerConfig()), ("pid_drag", quad_sim.controller_config("realistic"))):
        ctrl = quad_sim.GeometricController(QUAD.params, cfg)
        rms[name] = np.mean([quad_sim.fly(ref, QUAD, ctrl, disturbance=quad_sim.preset("realistic"),
                                          rng=np.random.default_rng(s)).rms_position_error for s in range(2)])
    assert rms["pid_drag"] < 0.7 * rms["pd"], rms


def test_fly_command_takes_a_physics_preset(tmp_path, capsys):
    from se3gym.cli import main

    assert main(["fly", "--regime", "agile", "--physics", "windy", "--waypoints", "2", "--no-rrd", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["physics"] == "windy" and res["waypoints_reached"] == 2 and res["rms_tracking_error"] > 1e-3
    with pytest.raises(SystemExit):
        main(["fly", "--physics", "stormy"])
