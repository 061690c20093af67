"""BatchSimulator: N vehicles in lock-step give the same flights as N single simulators."""
import numpy as np
import pytest

import quad_sim
from quad_sim.batch import BatchSimulator
from quad_sim.reference import circle, figure_eight, hover, step

QUAD = quad_sim.Quadrotor.crazyflie()


def _singles(refs, preset, seeds):
    cfg = quad_sim.controller_config(preset)
    out = []
    for r, s in zip(refs, seeds):
        sim = quad_sim.Simulator(QUAD, quad_sim.GeometricController(QUAD.params, cfg), disturbance=quad_sim.preset(preset))
        sim.reset_to_reference(r, rng=np.random.default_rng(s))
        out.append((sim, sim.fly(r)))
    return out


@pytest.mark.parametrize("preset", ["ideal", "realistic"])
def test_batch_equals_single_flights(preset):
    """References of different lengths; with noise, turbulence, latency and randomisation under
    `realistic` (each vehicle its own seed): every sample agrees with the single simulator's."""
    refs = [figure_eight(T=1.5), circle(radius=1.0, period=1.5, laps=0.6), hover(T=0.7), figure_eight(period=4.0, T=1.0)]
    seeds = [3, 4, 5, 6]
    b = BatchSimulator(len(refs), QUAD, controller_config=quad_sim.controller_config(preset),
                       disturbance=quad_sim.preset(preset))
    for i, (r, s) in enumerate(zip(refs, seeds)):
        b.reset_to_reference(i, r, rng=np.random.default_rng(s))
    logs = b.fly(refs)
    for (sim, single), lb, bs in zip(_singles(refs, preset, seeds), logs, b.sims):
        assert len(lb) == len(single)
        for name in ("position", "velocity", "rotation", "body_rates", "thrust", "moment", "rotor_speed", "e_R"):
            np.testing.assert_allclose(getattr(lb, name), getattr(single, name), rtol=1e-9, atol=1e-9, err_msg=name)
        np.testing.assert_array_equal(lb.saturated, single.saturated)
        if preset == "realistic":
            np.testing.assert_array_equal(lb.wind, single.wind)
            np.testing.assert_allclose(bs.controller.integral, sim.controller.integral, rtol=1e-9, atol=1e-12)
        assert bs.time == pytest.approx(sim.time) and not lb.crashed
    # the next flight continues each vehicle from where it stopped, as the single simulator does
    more = [hover(position=tuple(log.position[-1]), T=0.3) for log in logs]
    again = b.fly(more)
    for (sim, _), lb, r in zip(_singles(refs, preset, seeds), again, more):
        np.testing.assert_allclose(lb.position, sim.fly(r).position, rtol=0, atol=1e-9)


def test_crashes_drop_out_and_skipped_vehicles_wait():
    b = BatchSimulator(3, QUAD, disturbance=quad_sim.Disturbance())
    refs = [hover(T=0.5), step(T=0.5, delta=(3.0, 0.0, 0.0), t_step=0.0), None]
    b.reset_to_reference(0, refs[0])
    b.reset_to_reference(1, refs[1])
    b.reset(2, [0, 0, 1.0], np.eye(3), np.zeros(3), np.zeros(3))
    sim1 = quad_sim.Simulator(QUAD, disturbance=quad_sim.Disturbance(), divergence_bound=1.0)
    sim1.reset_to_reference(refs[1])
    single = sim1.fly(refs[1])
    logs = b.fly(refs)
    assert logs[2] is None and b[2].time == 0.0
    assert logs[1].crashed == single.crashed and logs[1].crash_reason == single.crash_reason
    assert len(logs[1]) == len(single) and not logs[0].crashed and len(logs[0]) == 251
    with pytest.raises(ValueError, match="need 3 references"):
        b.fly(refs[:2])
    with pytest.raises(ValueError, match="n must be an int >= 1"):
        BatchSimulator(0, QUAD)


def test_controller_batch_equals_the_scalar_law():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    N = 9
    for cfg in (quad_sim.ControllerConfig(), quad_sim.controller_config("realistic")):
        c = quad_sim.GeometricController(QUAD.params, cfg)
        args = [rng.normal(size=(N, 3)) * 0.2, rng.normal(size=(N, 3)), Rotation.random(N, random_state=2).as_matrix(),
                rng.normal(size=(N, 3)), rng.normal(size=(N, 3)) * 0.2, rng.normal(size=(N, 3)),
                rng.normal(size=(N, 3)) * 3, rng.normal(size=N), rng.normal(size=(N, 3)), rng.normal(size=(N, 3))]
        integ = np.zeros((N, 3))
        out = c.control_batch(*[a.copy() for a in args], dt=0.002, integral=integ)
        assert out[1].any()  # saturated rows take the scalar allocation
        for i in range(N):
            c.reset()
            for a, b in zip(out, c.control(*[a[i] for a in args], dt=0.002)):
                np.testing.assert_allclose(np.asarray(a)[i], b, rtol=1e-12, atol=1e-15)
