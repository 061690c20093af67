"""The Crazyflie MJCF model, its parameters, the mixer, and MuJoCo's actuation against the mixer."""
import re

import mujoco
import numpy as np
import pytest

from quad_sim import QuadParams, Quadrotor
from quad_sim import constants as C
from quad_sim.so3np import exp
from se3gym.paths import asset


@pytest.fixture(scope="module")
def quad():
    return Quadrotor.crazyflie()


def test_parameters_are_the_cited_crazyflie_brushless_figures(quad):
    p = quad.params
    assert p.mass == 0.044
    assert p.inertia == (3.3e-5, 3.6e-5, 5.9e-5)
    assert p.k_f == 4.052e-8 and p.k_m == 7.8e-10
    assert (p.omega_min, p.omega_max, p.tau_motor) == (0.0, 3100.0, 0.05)
    np.testing.assert_allclose(np.abs(p.rotor_xy), 0.0304)
    assert abs(p.arm - 0.043) < 1e-4
    assert abs(p.hover_omega - 1632) < 1.0
    assert abs(p.thrust_to_weight - 3.6) < 0.05
    assert sorted(p.yaw_sign) == [-1, -1, 1, 1]
    assert quad.timestep <= 0.002


def test_mixer_inverse_and_rows(quad):
    p = quad.params
    np.testing.assert_allclose(p.mixer_inv @ p.mixer, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(p.mixer @ p.mixer_inv, np.eye(4), atol=1e-12)
    u = p.mixer_inv @ np.array([p.mass * p.gravity, 0, 0, 0])
    np.testing.assert_allclose(u, p.mass * p.gravity / 4)  # hover: equal thrusts
    with pytest.raises(ValueError):
        p.mixer[0, 0] = 2.0  # read-only


def test_mujoco_actuation_equals_mixer_wrench(quad):
    """Random rotor thrusts at a random attitude: MuJoCo's accelerations are Newton-Euler with the
    mixer's (f, M) — this checks the sites, gears and reaction-torque signs of the XML."""
    p, m = quad.params, quad.model
    rng = np.random.default_rng(0)
    d = quad.make_data()
    for _ in range(5):
        R = exp(rng.normal(size=3))
        omega = rng.normal(size=3) * 3
        quad.set_state(d, [0, 0, 2], R, rng.normal(size=3), omega)
        u = rng.uniform(0, p.thrust_max, 4)
        d.ctrl[quad.actuator_ids] = u
        mujoco.mj_forward(m, d)
        wrench = p.mixer @ u
        acc = d.qacc[quad.qvel_adr : quad.qvel_adr + 3]
        np.testing.assert_allclose(acc, R[:, 2] * wrench[0] / p.mass - [0, 0, p.gravity], atol=1e-9)
        J = p.J
        alpha = np.linalg.solve(J, wrench[1:] - np.cross(omega, J @ omega))
        np.testing.assert_allclose(d.qacc[quad.qvel_adr + 3 : quad.qvel_adr + 6], alpha, rtol=1e-7, atol=1e-7)


def test_floor_contact(quad):
    d = quad.make_data()
    quad.set_state(d, [0, 0, 0.2], np.eye(3), [0, 0, 0], [0, 0, 0])
    assert d.ncon == 0
    for _ in range(600):  # free fall 0.2 m lands after ~0.2 s
        mujoco.mj_step(quad.model, d)
    assert d.ncon > 0
    assert abs(d.qpos[2] - 0.012) < 2e-3  # resting on the collision box's half-height


def test_with_params_changes_only_the_copy(quad):
    q2 = quad.with_params(mass=0.05, inertia=(4e-5, 4e-5, 6e-5))
    assert q2.params.mass == 0.05 and q2.params.inertia == (4e-5, 4e-5, 6e-5)
    assert quad.params.mass == 0.044 and quad.model.body_mass[quad.body_id] == 0.044


def _load_edited(tmp_path, old, new):
    text = asset(C.MODEL_FILE).read_text()
    assert old in text
    f = tmp_path / "cf.xml"
    f.write_text(text.replace(old, new, 1))
    return Quadrotor.from_xml(f)


def test_model_checks_reject_inconsistent_xml(tmp_path):
    with pytest.raises(ValueError, match="gear"):
        _load_edited(tmp_path, 'gear="0 0 1 0 0 -0.0192497532"', 'gear="0 0 1 0 0 -0.03"')
    with pytest.raises(ValueError, match="ctrlrange"):
        _load_edited(tmp_path, 'ctrlrange="0 0.3893972"', 'ctrlrange="0 0.35"')
    with pytest.raises(ValueError, match="rotor2"):
        _load_edited(tmp_path, 'name="rotor2"', 'name="rotorX"')
    with pytest.raises(ValueError, match="cf_k_f"):
        _load_edited(tmp_path, 'name="cf_k_f"', 'name="kf"')


def test_params_validation():
    good = dict(mass=0.044, inertia=(1e-5, 1e-5, 2e-5), rotor_xy=((1, 1), (-1, 1), (-1, -1), (1, -1)),
                yaw_sign=(-1, 1, -1, 1), k_f=1e-8, k_m=1e-10, omega_min=0.0, omega_max=3000.0, tau_motor=0.05)
    QuadParams(**good)
    for bad in (dict(mass=-1.0), dict(inertia=(1, 1)), dict(yaw_sign=(1, 1, 1, 2)), dict(omega_min=4000.0),
                dict(rotor_xy=((1, 1), (1, 1), (1, 1), (1, 1)))):
        with pytest.raises(ValueError):
            QuadParams(**(good | bad))


def test_xml_cites_its_figures():
    text = asset(C.MODEL_FILE).read_text()
    for fact in ("0.044 kg", "3.3, 3.6, 5.9)e-5", "0.043 m", "4.052e-8", "7.8e-10", "3100 rad/s", "0.05 s",
                 "1632 rad/s", "RotorPy", "Grafe", "Folk"):
        assert fact in text, fact
    assert re.search(r'timestep="0\.00[12]"', text)
