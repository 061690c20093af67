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
