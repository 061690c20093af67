"""Quadrotor penalties: parity with quad_sim.flatness, zero when satisfied, positive when violated."""
import math

import numpy as np
import pytest
import torch

from _finetune_helpers import params, poly_from_samples
from finetune.penalties import (QUAD_TERMS, QuadLimits, QuadState, alignment_angle, anchor, body_moments,
                                desired_force, flat_body_rates, quad_state, quad_terms, rotor_thrusts)
from quad_sim.flatness import flat_to_state, reference_from_twist


def limits(**kw):
    return QuadLimits.from_params(params(), **kw)


def test_force_thrust_moment_parity_with_flat_to_state(dtype):
    rng = np.random.default_rng(0)
    a, j, s = rng.normal(size=(3, 20, 3)) * (1.0, 2.0, 4.0)[0]
    yaw, yd, ydd = rng.normal(size=(3, 20))
    p = params()
    st = flat_to_state(a, j, s, yaw, yd, ydd, p.mass, p.inertia)
    t = lambda x: torch.as_tensor(x, dtype=dtype)  # noqa: E731
    tol = dict(rtol=1e-5, atol=1e-7) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-14)
    F = desired_force(t(a), p.mass, p.gravity)
    torch.testing.assert_close(F, t(st.force), **tol)
    torch.testing.assert_close(F.norm(dim=-1), t(st.thrust), **tol)  # flatness: f = F . b3 = |F|
    torch.testing.assert_close(body_moments(t(st.omega), t(st.omega_dot), p.inertia), t(st.moment), **tol)
    # the flatness attitude has its body z axis along F: the alignment mismatch vanishes
    F_body = (t(st.R).transpose(-1, -2) @ F[..., None])[..., 0]
    assert float(F_body[..., :2].abs().max()) < (1e-5 if dtype == torch.float32 else 1e-12)


def test_flat_body_rates_match_flat_to_state(dtype):
    """At the flatness attitude, the rates the jerk asks for are flat_to_state's, so the body-rate
    alignment term vanishes there (and only the yaw rate is free)."""
    rng = np.random.default_rng(1)
    a, j, s = rng.normal(size=(3, 20, 3)) * np.array([2.0, 5.0, 20.0])[:, None, None]
    yaw, yd, ydd = rng.normal(size=(3, 20))
    p = params()
    fs = flat_to_state(a, j, s, yaw, yd, ydd, p.mass, p.inertia)
    t = lambda x: torch.as_tensor(x, dtype=dtype)[None]  # noqa: E731 (one problem of 20 points)
    R = t(fs.R)
    st = QuadState(R=R, omega=t(fs.omega), omega_dot=t(fs.omega_dot), a_world=t(a),
                   F_body=(R.transpose(-1, -2) @ t(fs.force)[..., None])[..., 0], thrust=t(fs.thrust), moment=t(fs.moment),
                   jerk_body=(R.transpose(-1, -2) @ t(j)[..., None])[..., 0])
    tol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(flat_body_rates(st, limits()), t(fs.omega)[..., :2], **tol)
    for term in ("align_rate", "end_rate"):
        assert float(quad_terms(st, limits())[term]) < (1e-8 if dtype == torch.float32 else 1e-20)


def test_body_jerk_is_the_derivative_of_the_world_acceleration():
    """``R jerk_body`` against central differences of ``a_world`` along a rotating, accelerating plan."""
    from se3gym.trajectory import TwistPolynomial

    base = poly_from_samples(lambda t: torch.stack([0.4 * torch.sin(2 * t), 0.3 * t, -0.2 + 0.1 * t * t,
                                                    1.0 + 0 * t, 0.5 * torch.cos(t), 0.3 * t], -1), 2.0)
    lim = limits()
    n = 2000
    st = quad_state(base, torch.eye(3, dtype=torch.float64), lim, points=n)
    dt = 2.0 / n
    jerk_fd = (st.a_world[2:] - st.a_world[:-2]) / (2 * dt)
    jerk = (st.R @ st.jerk_body[..., None])[..., 0][1:-1]
    torch.testing.assert_close(jerk, jerk_fd, rtol=1e-4, atol=1e-4 * float(jerk.abs().max()))
    assert isinstance(base, TwistPolynomial)


def test_world_acceleration_matches_reference_from_twist():
    T = 2.0
    poly = poly_from_samples(lambda t: torch.stack([0.3 * torch.sin(t), 0.2 * t, 0.1 * t * t, 0.4 + 0 * t,
                                                    0.3 * torch.cos(2 * t), -0.2 * t], -1), T)
    n = 40
    ref = reference_from_twist(poly, np.eye(4), T / n)
    st = quad_state(poly, torch.eye(4, dtype=torch.float64)[:3, :3], limits(), points=n)
    assert len(ref.t) == n + 1
    np.testing.assert_allclose(st.a_world.numpy(), ref.x_ddot, rtol=1e-10, atol=1e-10)


def _vertical(vz):
    """Pure vertical motion, no rotation, vertical body speed vz(t) [m/s]."""
    def fn(t):
        z = torch.zeros_like(t)
        return torch.stack([z, z, z, z, z, vz(t)], -1)
    return fn


def _terms(fn, T=2.0, R0=None, lim=None):
    lim = lim or limits()
    poly = poly_from_samples(fn, T)
    R0 = torch.eye(3, dtype=torch.float64) if R0 is None else R0
    st = quad_state(poly, R0, lim, points=32)
    return quad_terms(st, lim), st


def test_all_terms_zero_on_a_feasible_vertical_move():
    c, st = _terms(_vertical(lambda t: 0.5 * torch.sin(math.pi * t)))
    for k in QUAD_TERMS:
        assert float(c[k]) == 0.0, k
    assert float(alignment_angle(st).abs().max()) == 0.0


def _tilted(deg):
    th = math.radians(deg)
    return torch.tensor([[1, 0, 0], [0, math.cos(th), -math.sin(th)], [0, math.sin(th), math.cos(th)]],
                        dtype=torch.float64)


def _spin(wz):
    def fn(t):
        z = torch.zeros_like(t)
        return torch.stack([z, z, wz + z, z, z, z], -1)
    return fn


def _horizontal(t):
    z = torch.zeros_like(t)
    return torch.stack([z, z, z, 0.5 * torch.sin(t), z, z], -1)  # v_x: accelerating sideways, level


def _roll(t):
    z = torch.zeros_like(t)
    return torch.stack([0.5 * torch.sin(3 * t), z, z, z, z, z], -1)


# (term, satisfying case, violating case): each case is (twist fn, R0 or None, limits kwargs)
CASES = [
    ("align", (_vertical(lambda t: 0 * t), None, {}), (_horizontal, None, {})),
    ("rate", (_spin(2.9), None, {}), (_spin(3.1), None, {})),
    ("tilt", (_spin(0.0), _tilted(29.0), {}), (_spin(0.0), _tilted(31.0), {})),
    # vertical acceleration 15 / 40 m/s^2 (f = m (g + a) below / above 0.8 x 4 rotor maxima), then
    # -6 / -7.5 m/s^2 (f above / below 0.3 m g)
    ("thrust", (_vertical(lambda t: 15.0 * t), None, {}), (_vertical(lambda t: 40.0 * t), None, {})),
    ("thrust", (_vertical(lambda t: -6.0 * t), None, {}), (_vertical(lambda t: -7.5 * t), None, {})),
    ("moment", (_roll, None, {}), (_roll, None, {"moment_margin": 1e-3})),
    # 15 m/s^2 up: each rotor at m (g + 15) / 4, below 0.9 of its maximum, above 0.5 of it
    ("rotor", (_vertical(lambda t: 15.0 * t), None, {}), (_vertical(lambda t: 15.0 * t), None, {"rotor_margin": 0.5})),
    # rolling in place: no jerk asks for that rate
    ("align_rate", (_spin(2.0), None, {}), (_roll, None, {})),
    ("end_rate", (_spin(2.0), None, {}), (_roll, None, {})),
]


@pytest.mark.parametrize("term,ok,bad", CASES, ids=[c[0] for c in CASES])
def test_penalty_zero_when_satisfied_positive_when_violated(term, ok, bad):
    for (fn, R0, kw), positive in ((ok, False), (bad, True)):
        c, _ = _terms(fn, R0=R0, lim=limits(**kw))
        assert (float(c[term]) > 0) == positive, (term, positive, float(c[term]))


def _state(thrust, moment):
    """A one-point QuadState with the given collective thrust [N] and moments (3,) [N m] (level, at rest)."""
    z = torch.zeros(1, 3, dtype=torch.float64)
    return QuadState(R=torch.eye(3, dtype=torch.float64)[None], omega=z, omega_dot=z, a_world=z,
                     F_body=torch.tensor([[0.0, 0.0, thrust]], dtype=torch.float64),
                     thrust=torch.tensor([thrust], dtype=torch.float64),
                     moment=torch.tensor([moment], dtype=torch.float64))


def test_rotor_thrusts_invert_the_mixer():
    p, lim = params(), limits()
    st = _state(p.mass * p.gravity, [0.0, 0.0, 0.0])
    torch.testing.assert_close(rotor_thrusts(st, lim), torch.full((1, 4), p.mass * p.gravity / 4, dtype=torch.float64))
    u = np.array([0.5, 1e-3, -2e-3, 5e-4])
    f = rotor_thrusts(_state(u[0], u[1:].tolist()), lim)[0].numpy()
    np.testing.assert_allclose(np.asarray(p.mixer) @ f, u, rtol=1e-12, atol=1e-15)


def test_rotor_term_binds_where_collective_and_moment_bounds_hold():
    """At 0.75 of the four rotors' maximum with 0.45 of the largest yaw moment, thrust and moment are each
    inside their bounds, but two rotors would have to give more than they can."""
    p, lim = params(), limits()
    yaw_max = float(np.abs(np.asarray(p.mixer)[3]).sum() * p.thrust_max / 2)
    c = quad_terms(_state(0.75 * 4 * p.thrust_max, [0.0, 0.0, 0.45 * yaw_max]), lim)
    assert float(c["thrust"]) == 0.0 and float(c["moment"]) == 0.0
    assert float(c["rotor"]) > 0.0
    assert float(quad_terms(_state(0.75 * 4 * p.thrust_max, [0.0, 0.0, 0.0]), lim)["rotor"]) == 0.0
    no_mixer = QuadLimits(**{**lim.as_dict(), "mixer_inv": None})
    assert float(quad_terms(_state(0.75 * 4 * p.thrust_max, [0.0, 0.0, 0.45 * yaw_max]), no_mixer)["rotor"]) == 0.0


def test_penalties_differentiable_float64():
    lim = limits(moment_margin=1e-3)
    base = poly_from_samples(lambda t: torch.stack([0.5 * torch.sin(3 * t), 0.2 * t, 3.2 + 0 * t,
                                                    0.5 * torch.sin(t), 0 * t, 40.0 * t], -1), 2.0)
    R0 = _tilted(35.0)

    def f(a):
        from se3gym.trajectory import TwistPolynomial

        c = quad_terms(quad_state(TwistPolynomial.from_normalized(a, base.T), R0, lim, points=8), lim)
        return torch.stack([c[k] for k in QUAD_TERMS])

    assert all(float(v) > 0 for v in f(base.normalized))
    assert torch.autograd.gradcheck(f, (base.normalized.clone().requires_grad_(),), eps=1e-6, atol=1e-5)


def test_anchor_zero_iff_same_plan():
    W = torch.diag(torch.tensor([0.01, 0.02, 0.03, 1.0, 1.0, 1.0], dtype=torch.float64))
    p = poly_from_samples(_horizontal, 2.0)
    assert float(anchor(p, p, W)) == 0.0
    q = poly_from_samples(lambda t: _horizontal(t) * 1.01, 2.0)
    assert float(anchor(q, p, W)) > 0
    from se3gym.trajectory import TwistPolynomial

    slower = TwistPolynomial.from_normalized(p.normalized, p.T * 1.1)
    torch.testing.assert_close(anchor(slower, p, W), torch.tensor(0.01, dtype=torch.float64))


def test_limits_validation():
    with pytest.raises(ValueError, match="tilt_max"):
        QuadLimits(mass=1.0, inertia=(1, 1, 1), tilt_max=2.0)
    with pytest.raises(ValueError, match="thrust_min"):
        QuadLimits(mass=1.0, inertia=(1, 1, 1), thrust_min=2.0, thrust_max=1.0)
    with pytest.raises(ValueError, match="inertia"):
        QuadLimits(mass=1.0, inertia=(1, -1, 1))
    with pytest.raises(ValueError, match="rotor_min"):
        QuadLimits(mass=1.0, inertia=(1, 1, 1), rotor_min=1.0, rotor_max=0.5)
    with pytest.raises(ValueError, match="mixer_inv"):
        QuadLimits(mass=1.0, inertia=(1, 1, 1), mixer_inv=((1.0, 0.0), (0.0, 1.0)))


def test_bad_inputs_raise():
    p = poly_from_samples(_horizontal, 2.0)
    with pytest.raises(ValueError, match="R0"):
        quad_state(p, torch.eye(4, dtype=torch.float64), limits())
    with pytest.raises(ValueError, match="points"):
        quad_state(p, torch.eye(3, dtype=torch.float64), limits(), points=0)
    with pytest.raises(ValueError, match="plan"):
        quad_state(torch.zeros(6), torch.eye(3, dtype=torch.float64), limits())
    with pytest.raises(ValueError, match="a_world"):
        desired_force(torch.zeros(2, dtype=torch.float64), 1.0)
    with pytest.raises(ValueError, match="W"):
        anchor(p, p, torch.eye(5, dtype=torch.float64))
