import pytest
import torch

from se3gym.envs.units import QUAD_LENGTH_UNIT, PlanningUnits
from se3gym.geometry import metrics
from se3gym.trajectory import TwistPolynomial

J = (3.3e-5, 3.6e-5, 5.9e-5)
M = 0.044


def _poly(gen):
    return TwistPolynomial.from_normalized(0.5 * torch.randn(3, 6, 8, generator=gen, dtype=torch.float64), 2.0)


def test_round_trips(gen):
    u = PlanningUnits(length=0.25)
    xi = torch.randn(5, 6, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(u.twist_from_planning(u.twist_to_planning(xi)), xi)
    g = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    g[:, :3, 3] = torch.randn(2, 3, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(u.pose_from_planning(u.pose_to_planning(g)), g)


def test_poses_map_exactly(gen):
    """Integrating the SI polynomial gives the planning-unit poses with translations times ell."""
    u = PlanningUnits(length=0.3)
    poly = _poly(gen)
    g_plan = poly.end_pose(64)
    g_si = u.poly_from_planning(poly).end_pose(64)
    torch.testing.assert_close(g_si, u.pose_from_planning(g_plan), rtol=1e-12, atol=1e-12)


def test_metric_is_scaled_isometry(gen):
    """<xi, xi>_{W_quad} = m ell^2 <xi', xi'>_{W'}: energies differ by a constant factor only."""
    u = PlanningUnits()
    W_si = metrics.WH(torch.tensor(J, dtype=torch.float64), torch.tensor(M, dtype=torch.float64))
    W_plan = u.metric(M, J)
    xi = torch.randn(10, 6, generator=gen, dtype=torch.float64)
    xp = u.twist_to_planning(xi)
    e_si = torch.einsum("ni,ij,nj->n", xi, W_si, xi)
    e_plan = torch.einsum("ni,ij,nj->n", xp, W_plan, xp)
    torch.testing.assert_close(e_si, M * QUAD_LENGTH_UNIT**2 * e_plan)
    rot = torch.diagonal(W_plan)[:3]  # inside the sampled body-unit range of H / (m L^2)
    assert bool(((rot > 0.006) & (rot < 0.1)).all())


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), "1"])
def test_bad_length(bad):
    with pytest.raises(ValueError, match="length"):
        PlanningUnits(length=bad)


# --- the time unit (agility) -------------------------------------------------------------------
TAUS = [1.0, 0.5, 0.3]


@pytest.mark.parametrize("tau", TAUS)
def test_time_unit_round_trips_every_derivative(tau, gen):
    u = PlanningUnits(length=0.25, time=tau)
    xi = torch.randn(5, 6, generator=gen, dtype=torch.float64)
    for k in range(3):
        torch.testing.assert_close(u.twist_from_planning(u.twist_to_planning(xi, order=k), order=k), xi)
        xp = u.twist_to_planning(xi, order=k)  # xi'^(k) = tau^(k+1) (omega, v / ell)
        torch.testing.assert_close(xp[:, :3], xi[:, :3] * tau ** (k + 1))
        torch.testing.assert_close(xp[:, 3:], xi[:, 3:] * tau ** (k + 1) / 0.25)
    poly = _poly(gen)
    back = u.poly_to_planning(u.poly_from_planning(poly))
    torch.testing.assert_close(back.normalized, poly.normalized)
    torch.testing.assert_close(back.T, poly.T)
    assert u.time_to_planning(u.time_from_planning(1.7)) == pytest.approx(1.7)


@pytest.mark.parametrize("tau", TAUS)
def test_si_plan_is_the_planning_plan_in_fast_time(tau, gen):
    """The SI polynomial at time t is the planning one at t / tau, converted; its duration is tau T';
    its poses are the planning poses (translations x ell)."""
    u = PlanningUnits(length=0.3, time=tau)
    poly = _poly(gen)
    si = u.poly_from_planning(poly)
    torch.testing.assert_close(si.T, poly.T * tau)
    t = torch.linspace(0.0, 1.0, 7, dtype=torch.float64)[None] * si.T[:, None]  # (3, 7) SI times
    for k in range(2):
        torch.testing.assert_close(si.twist(t, order=k), u.twist_from_planning(poly.twist(t / tau, order=k), order=k))
    torch.testing.assert_close(si.end_pose(64), u.pose_from_planning(poly.end_pose(64)), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("s", [1, 2, 3])
def test_energy_and_time_weight_scale_together(s, gen):
    """With ell = 1 (so the metric applies to both), J_s(SI) = tau^(1-2s) J_s(planning), and the free-T
    objective J_s + alpha_t T in SI is the planning one times tau^(1-2s): the same optimum."""
    tau = 0.4
    u = PlanningUnits(length=1.0, time=tau)
    W = metrics.sample("WCB", 3, generator=gen).double()
    poly = _poly(gen)
    J_plan, J_si = poly.energy(W, s), u.poly_from_planning(poly).energy(W, s)
    torch.testing.assert_close(J_si, u.energy_from_planning(J_plan, s), rtol=1e-9, atol=0)
    torch.testing.assert_close(J_si, J_plan * tau ** (1 - 2 * s), rtol=1e-9, atol=0)
    a_plan = 50.0
    obj_si = J_si + u.alpha_t_from_planning(a_plan, s) * u.time_from_planning(poly.T)
    torch.testing.assert_close(obj_si, tau ** (1 - 2 * s) * (J_plan + a_plan * poly.T), rtol=1e-9, atol=0)


def test_agility_envelope():
    u = PlanningUnits.agile(3.0)
    assert u.time == pytest.approx(1 / 3) and u.agility == pytest.approx(3.0)
    env = u.envelope()
    assert env["speed"] == pytest.approx(1.5) and env["acceleration"] == pytest.approx(9.0)
    assert env["body_rate"] == pytest.approx(9.0) and env["segment"] == pytest.approx(0.75)
    assert env["T_max"] == pytest.approx(10 / 3)
    assert PlanningUnits().envelope()["speed"] == pytest.approx(0.5)
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match="agility"):
            PlanningUnits.agile(bad)
    with pytest.raises(ValueError, match="time"):
        PlanningUnits(time=0.0)
    with pytest.raises(ValueError, match="order"):
        PlanningUnits().twist_to_planning(torch.zeros(6), order=-1)
