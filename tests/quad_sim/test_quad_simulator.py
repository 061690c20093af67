"""quad_sim.Simulator: segments continue the state exactly, state(), resets, crashes, log concatenation."""
import numpy as np
import pytest

import quad_sim
from quad_sim import reference as refs
from quad_sim.flight import concatenate_logs
from quad_sim.reference import FlatReference


def _slice(ref: FlatReference, i0: int, i1: int) -> FlatReference:
    return FlatReference(*(getattr(ref, n)[i0:i1] for n in ("t", "x", "x_dot", "x_ddot", "x_dddot", "x_ddddot",
                                                             "yaw", "yaw_dot", "yaw_ddot")))


@pytest.fixture(scope="module")
def quad():
    return quad_sim.Quadrotor.crazyflie()


def test_two_segments_equal_one_flight(quad):
    """Flying a reference in two pieces (split on the control grid) continues the state: same
    trajectory as one flight, and the same as the ``fly`` wrapper."""
    ref = refs.figure_eight(T=1.2, dt=0.002)
    whole = quad_sim.fly(ref, quad)
    sim = quad_sim.Simulator(quad)
    sim.reset_to_reference(ref)
    a = sim.fly(_slice(ref, 0, 301))
    s = sim.state()
    np.testing.assert_array_equal(s.position, a.position[-1])
    np.testing.assert_array_equal(s.rotor_speeds, a.rotor_speed[-1])
    assert s.t == pytest.approx(a.t[-1])
    b = sim.fly(_slice(ref, 300, len(ref)))
    joined = concatenate_logs([a, b])
    assert len(joined) == len(whole)
    np.testing.assert_allclose(joined.t, whole.t, atol=1e-12)
    np.testing.assert_allclose(joined.position, whole.position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(joined.rotor_speed, whole.rotor_speed, rtol=0, atol=1e-6)


def test_reset_state_round_trip(quad):
    sim = quad_sim.Simulator(quad)
    R = quad_sim.flatness.attitude_from_force(np.array([0.1, 0.0, 1.0]), 0.3)
    s = sim.reset([0.1, 0.2, 1.0], R, [0.3, 0.0, 0.0], [0.0, 0.1, 0.0], t=2.0)
    np.testing.assert_allclose(s.R, R, atol=1e-12)
    np.testing.assert_allclose(s.position, [0.1, 0.2, 1.0])
    np.testing.assert_allclose(s.v_world, [0.3, 0.0, 0.0])
    np.testing.assert_allclose(s.omega_body, [0.0, 0.1, 0.0])
    np.testing.assert_allclose(s.rotor_speeds, quad.params.hover_omega)
    assert s.t == 2.0


def test_bad_reset_and_order(quad):
    sim = quad_sim.Simulator(quad)
    with pytest.raises(RuntimeError, match="before reset"):
        sim.state()
    with pytest.raises(ValueError, match="position"):
        sim.reset([0, 0], np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="rotation"):
        sim.reset(np.zeros(3), 2 * np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        sim.reset([0, 0, np.nan], np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="500 Hz"):
        quad_sim.Simulator(quad, dt_control=0.01)


def test_crash_then_refuse_until_reset(quad):
    sim = quad_sim.Simulator(quad, divergence_bound=0.2)
    sim.reset([0.0, 0.0, 1.0], np.eye(3), np.zeros(3), np.zeros(3))
    log = sim.fly(refs.step(start=(0.0, 0.0, 1.0), delta=(1.0, 0.0, 0.0), t_step=0.0, T=1.0))
    assert log.crashed and sim.crashed and "divergence" in log.crash_reason
    with pytest.raises(RuntimeError, match="crashed"):
        sim.fly(refs.hover(T=0.5))
    sim.reset([0.0, 0.0, 1.0], np.eye(3), np.zeros(3), np.zeros(3))
    assert not sim.fly(refs.hover(T=0.5)).crashed


def test_rendering_then_torch_dynamo_does_not_crash(tmp_path):
    """Mesa's llvmpipe and triton both load an LLVM: a frame rendered before ``import torch._dynamo``
    (what stable-baselines3 does when it builds a policy) used to kill the process (segfault)."""
    import os
    import subprocess
    import sys

    code = ("import quad_sim\nfrom quad_sim.reference import hover\ns = quad_sim.Simulator()\n"
            "s.reset_to_reference(hover(T=0.1))\nassert s.render(32, 24).shape == (24, 32, 3)\n"
            "import torch._dynamo\nprint('ok')")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["MUJOCO_GL"] = "egl"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300,
                         env=env)
    assert out.returncode == 0 and out.stdout.strip() == "ok", (out.returncode, out.stderr[-2000:])
