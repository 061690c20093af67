"""The compiled closed loop (quad_sim._loop) flies the same flights as the numpy reference loop."""
import mujoco
import numpy as np
import pytest

import quad_sim
from quad_sim import _loop
from quad_sim.batch import BatchSimulator
from quad_sim.reference import circle, figure_eight, hover, min_jerk, step

pytestmark = pytest.mark.skipif(not _loop.available(), reason=f"compiled loop unavailable: {_loop.unavailable_reason()}")

QUAD = quad_sim.Quadrotor.crazyflie()
FIELDS = ("t", "position", "velocity", "quat_wxyz", "rotation", "body_rates", "desired_rotation", "thrust", "moment",
          "rotor_thrust_cmd", "rotor_speed", "rotor_speed_cmd", "e_R", "e_omega")


def _sim(preset, loop, **kw):
    return quad_sim.Simulator(QUAD, quad_sim.GeometricController(QUAD.params, quad_sim.controller_config(preset)),
                              disturbance=quad_sim.preset(preset), loop=loop, **kw)


def _same(a, b, tol=1e-9):
    assert len(a) == len(b)
    for name in FIELDS:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=tol, atol=tol, err_msg=name)
    np.testing.assert_array_equal(a.saturated, b.saturated)
    for name in ("wind", "aero_force"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_allclose(x, y, rtol=tol, atol=tol, err_msg=name)
    assert (a.crashed, a.crash_reason) == (b.crashed, b.crash_reason)


@pytest.mark.parametrize("preset", ["ideal", "realistic", "windy"])
def test_compiled_equals_python_flight_after_flight(preset):
    """Noise, latency, turbulence, gusts, aerodynamics, drag feed-forward, integral action and
    randomised parameters (windy, realistic); the second flight continues the first (latency
    history, integral, rotor speeds, wind)."""
    refs = [figure_eight(T=2.0), hover(position=(0.0, 0.0, 1.0), T=0.6)]
    sims = {loop: _sim(preset, loop) for loop in _loop.LOOPS}
    for s in sims.values():
        s.reset_to_reference(refs[0], rng=np.random.default_rng(11))
    for r in refs:
        r = r if r is refs[0] else hover(position=tuple(sims["python"].state().position), T=0.6)
        a, b = sims["compiled"].fly(r), sims["python"].fly(r)
        _same(a, b)
    c, p = sims["compiled"], sims["python"]
    np.testing.assert_allclose(c.controller.integral, p.controller.integral, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(c._w, p._w, rtol=1e-12)
    assert len(c._history) == len(p._history) == quad_sim.preset(preset).latency_steps + (preset != "ideal")
    assert c.time == p.time


def test_saturation_and_crashes_agree():
    # a set-point step saturates the rotors; a 3 m step diverges; a descent into the floor hits the ground
    refs = [step(T=1.5), step(T=0.6, delta=(3.0, 0.0, 0.0), t_step=0.1),
            min_jerk((0.0, 0.0, 0.5), (0.0, 0.0, -0.3), T=1.0)]
    reasons = []
    for r in refs:
        a, b = (quad_sim.fly(r, QUAD, loop=loop) for loop in _loop.LOOPS)
        _same(a, b)
        reasons.append(a.crash_reason)
    assert quad_sim.fly(refs[0], QUAD).saturated.any()
    assert reasons[0] is None and reasons[1].startswith("divergence") and reasons[2] in ("ground contact", "below the floor")


@pytest.mark.parametrize("warning, reason", [("mjWARN_BADQACC", "simulation unstable"), ("mjWARN_BADCTRL", "non-finite")])
def test_mujoco_warnings_end_the_flight(warning, reason):
    """The kernel reads MuJoCo's warning counters in place (found by data_offsets), as the Python
    loop reads them through the bindings."""
    r = hover(T=0.2)
    for loop in _loop.LOOPS:
        sim = quad_sim.Simulator(QUAD, loop=loop)
        sim.reset_to_reference(r)
        sim.data.warning[getattr(mujoco.mjtWarning, warning)].number = 1
        log = sim.fly(r)
        assert log.crashed and log.crash_reason.startswith(reason) and len(log) == 0, loop


def test_data_offsets_read_the_fields():
    off_ncon, off_warn = _loop.data_offsets()
    import ctypes

    d = QUAD.make_data()
    d.ncon = 3
    d.warning[int(mujoco.mjtWarning.mjWARN_BADQVEL)].number = 7
    assert ctypes.c_int32.from_address(d._address + off_ncon).value == 3
    assert ctypes.c_int32.from_address(d._address + off_warn + 8 * int(mujoco.mjtWarning.mjWARN_BADQVEL) + 4).value == 7
    d.ncon = 0


def test_batch_compiled_equals_python_on_any_thread_count():
    refs = [figure_eight(T=1.0), circle(radius=1.0, period=1.5, laps=0.5), None, hover(T=0.4), figure_eight(T=0.7)]
    logs = {}
    for loop, threads in (("python", 1), ("compiled", 1), ("compiled", 2), ("compiled", 3)):
        b = BatchSimulator(len(refs), QUAD, controller_config=quad_sim.controller_config("realistic"),
                           disturbance=quad_sim.preset("realistic"), loop=loop, threads=threads)
        for i, r in enumerate(refs):
            if r is not None:
                b.reset_to_reference(i, r, rng=np.random.default_rng(i))
        logs[loop, threads] = b.fly(refs)
    ref_logs = logs["python", 1]
    for key, ls in logs.items():
        for a, b in zip(ls, ref_logs):
            assert (a is None) == (b is None)
            if a is not None:
                _same(a, b)
    with pytest.raises(ValueError, match="threads must be an int"):
        BatchSimulator(2, QUAD, threads=0)
    with pytest.raises(ValueError, match="loop must be one of"):
        quad_sim.Simulator(QUAD, loop="cuda")


def test_with_timestep_halves_the_physics_steps():
    coarse = QUAD.with_timestep(0.002)
    assert coarse.timestep == 0.002 and QUAD.timestep == 0.001 and coarse.params == QUAD.params
    sim = quad_sim.Simulator(coarse)
    assert sim.n_sub == 1 and quad_sim.Simulator(QUAD).n_sub == 2
    r = figure_eight(T=3.0)
    fine, rough = quad_sim.fly(r, QUAD), quad_sim.fly(r, coarse)
    assert rough.rms_position_error < 5e-3 and not rough.crashed
    assert 0 < np.abs(rough.position - fine.position).max() < 5e-3  # a different integration, close
    with pytest.raises(ValueError, match="timestep must be a number"):
        QUAD.with_timestep(0.0)
    with pytest.raises(ValueError, match="whole multiple"):
        quad_sim.Simulator(QUAD.with_timestep(0.0015))


def test_a_controller_subclass_is_flown_by_the_python_loop():
    class Custom(quad_sim.GeometricController):
        def control(self, *args):
            return super().control(*args)

    assert quad_sim.Simulator(QUAD, Custom(QUAD.params)).loop == "python"
    assert quad_sim.Simulator(QUAD).loop == "compiled"
    with pytest.raises(ValueError, match="overrides it"):
        quad_sim.Simulator(QUAD, Custom(QUAD.params), loop="compiled")


def test_compiled_resample_equals_the_numpy_formulas(monkeypatch):
    from quad_sim import reference as R

    ref = circle(radius=0.7, period=2.0, laps=0.5)  # heading along the velocity: every column moves
    tq = ref.t[0] + np.linspace(0.0, ref.duration, 257)
    fast = ref.resample(tq)
    monkeypatch.setattr(R, "_resample_kernel", None)
    slow = ref.resample(tq)
    for name in ("x", "x_dot", "x_ddot", "x_dddot", "x_ddddot", "yaw", "yaw_dot", "yaw_ddot"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)


def test_compiled_flat_to_state_equals_the_numpy_formulas(monkeypatch):
    from quad_sim import flatness as FL

    rng = np.random.default_rng(4)
    n = 50  # random jets (accelerations away from free fall) and headings: every term of the formulas
    args = (rng.normal(size=(n, 3)) * 3, rng.normal(size=(n, 3)) * 20, rng.normal(size=(n, 3)) * 200,
            rng.uniform(-3, 3, n), rng.normal(size=n) * 2, rng.normal(size=n) * 10)
    J = np.array([[2.0e-5, 1e-7, 0.0], [1e-7, 2.1e-5, 0.0], [0.0, 0.0, 3.2e-5]])
    fast = FL.flat_to_state(*args, 0.04, J)
    monkeypatch.setattr(FL, "_flat_kernel", None)
    slow = FL.flat_to_state(*args, 0.04, J)
    for name in ("R", "omega", "omega_dot", "thrust", "moment", "force"):
        np.testing.assert_allclose(getattr(fast, name), getattr(slow, name), rtol=1e-12, atol=1e-12, err_msg=name)
