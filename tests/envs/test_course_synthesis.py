import json

import numpy as np
import pytest
import torch

from se3gym.envs.course import MAX_SEGMENT, Course, load_course, pass_through_twists, random_course
from se3gym.envs.synthesis import plan_course, restrict
from se3gym.envs.units import PlanningUnits
from se3gym.generator import Generator
from se3gym.trajectory import TwistPolynomial

J = (3.3e-5, 3.6e-5, 5.9e-5)
M = 0.044


@pytest.fixture(scope="module")
def planner():
    torch.manual_seed(0)
    gen = Generator().eval()
    return lambda bd, W: gen.plan(bd, W, refine=True)


def test_restrict_is_exact_prefix(gen):
    poly = TwistPolynomial.from_normalized(torch.randn(6, 9, generator=gen, dtype=torch.float64), 2.0)
    head = restrict(poly, 0.3)
    t = torch.linspace(0, 0.6, 7, dtype=torch.float64)
    for k in range(3):
        torch.testing.assert_close(head.twist(t, order=k), poly.twist(t, order=k))
    with pytest.raises(ValueError, match="fraction"):
        restrict(poly, 0.0)


def test_random_course_is_seeded_and_valid():
    a, b = random_course(5, seed=3), random_course(5, seed=3)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.array_equal(a.positions, random_course(5, seed=4).positions)
    legs = np.linalg.norm(np.diff(np.vstack([a.start_position, a.positions]), axis=0), axis=1)
    assert legs.max() <= MAX_SEGMENT


def test_pass_through_twists_rest_at_the_end():
    c = random_course(3, seed=1)
    xi, dxi = pass_through_twists(c, speed=0.2)
    np.testing.assert_allclose(np.linalg.norm(xi[:-1, 3:], axis=1), 0.2)
    np.testing.assert_array_equal(xi[-1], 0.0)
    np.testing.assert_array_equal(dxi, 0.0)


def test_thrust_waypoints_are_the_flat_states_of_the_turn():
    """``waypoint_attitude="thrust"``: at an intermediate waypoint the attitude, body rates and twist
    derivative are those a quadrotor has on the circle through it and its neighbours (the flatness
    map of that circle's acceleration, jerk and snap at the course's yaw); the speed and its direction
    are the level mode's; the last waypoint rests level; a straight course stays level; bad names are refused."""
    from quad_sim.flatness import flat_to_state
    from se3gym.envs.course import THRUST_PASS_ACC_MAX, pass_through

    c = random_course(4, seed=5, leg=(1.0, 1.5), length_unit=0.5, max_bend=1.0)
    xi0, dxi0, R0 = pass_through(c, 1.6, "level")
    xi, dxi, R = pass_through(c, 1.6, "thrust")
    np.testing.assert_allclose(R0, c.poses()[:, :3, :3], atol=0)
    pts = np.vstack([c.start_position[None], c.positions])
    g = 9.81
    for k in range(c.K - 1):
        # the velocity: the same speed along the same world direction
        np.testing.assert_allclose(R[k] @ xi[k, 3:], R0[k] @ xi0[k, 3:], atol=1e-12)
        # the circle through the three points, by its circumcentre
        a, b, e = pts[k], pts[k + 1], pts[k + 2]
        ab, ae = b - a, e - a
        nrm = np.cross(ab, ae)
        centre = a + (np.dot(ae, ae) * np.cross(nrm, ab) + np.dot(ab, ab) * np.cross(ae, nrm)) / (2 * np.dot(nrm, nrm))
        radius = np.linalg.norm(b - centre)
        a_c = min(1.6**2 / radius, THRUST_PASS_ACC_MAX)
        acc = R[k] @ (dxi[k, 3:] + np.cross(xi[k, :3], xi[k, 3:]))  # world acceleration from the body twist
        assert np.linalg.norm(acc) == pytest.approx(a_c, rel=1e-9)
        assert np.dot(acc, xi0[k, 3:] @ R0[k].T) == pytest.approx(0.0, abs=1e-9)  # centripetal: normal to v
        # body z along a + g e3, the heading the course's yaw
        f = acc + g * np.array([0.0, 0.0, 1.0])
        np.testing.assert_allclose(R[k][:, 2], f / np.linalg.norm(f), atol=1e-6)
        fs = flat_to_state(acc[None], np.zeros((1, 3)), np.zeros((1, 3)), np.array([c.yaws[k]]), np.zeros(1),
                           np.zeros(1), 1.0, (1.0, 1.0, 1.0))
        np.testing.assert_allclose(R[k], fs.R[0], atol=1e-12)  # the flatness attitude at the course's yaw
        # body rates from the turn's jerk j = -v^3 kappa^2 t (scaled as the acceleration):
        # omega_x = -j_b,y / |f|, omega_y = j_b,x / |f| (per unit mass), j_b = R^T j
        t_hat = xi0[k, 3:] @ R0[k].T / 1.6
        j_b = R[k].T @ (-(a_c / radius) * 1.6 * t_hat)
        np.testing.assert_allclose(xi[k, :2], np.array([-j_b[1], j_b[0]]) / np.linalg.norm(f), atol=1e-9)
        assert np.linalg.norm(xi[k, :3]) > 0  # the turn's body rates
    np.testing.assert_array_equal(xi[-1], 0.0)
    np.testing.assert_array_equal(dxi[-1], 0.0)
    np.testing.assert_allclose(R[-1], R0[-1], atol=0)
    straight = Course(start_position=np.array([0.0, 0, 1]), start_yaw=0.0, positions=np.array([[1.0, 0, 1], [2.0, 0, 1], [3.0, 0, 1]]),
                      yaws=np.zeros(3), twists=np.full((3, 6), np.nan), twist_dots=np.full((3, 6), np.nan))
    for out0, out1 in zip(pass_through(straight, 1.0, "level"), pass_through(straight, 1.0, "thrust")):
        np.testing.assert_allclose(out1, out0, atol=1e-12)
    with pytest.raises(ValueError, match="waypoint_attitude"):
        pass_through(c, 1.0, "tilted")


@pytest.mark.parametrize("replan", [None, 0.3])
def test_plan_is_c1_and_reaches_goals(planner, replan):
    u = PlanningUnits()
    W = u.metric(M, J)
    course = random_course(3, seed=2)
    plan = plan_course(course, planner, W, u, replan_fraction=replan)
    assert len(plan.segments) == (3 if replan is None else 6)
    # C^1 in twist and continuous in pose at every junction
    for a, b in zip(plan.segments[:-1], plan.segments[1:]):
        Ta = a.poly.T.reshape(1)
        for k in range(2):
            torch.testing.assert_close(a.poly.twist(Ta, order=k)[0], b.poly.twist(torch.zeros(1, dtype=torch.float64), order=k)[0],
                                       rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.end_pose(), b.g0, atol=1e-12)
    assert plan.terminal_errors().max() < 1e-5
    ref = plan.reference(dt=0.01)
    assert ref.duration == pytest.approx(plan.total_time, abs=1e-9)


def _write(tmp_path, obj, name="c.json"):
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


@pytest.mark.parametrize(
    "content, msg",
    [
        ("{not json", "not valid JSON"),
        ({"start": {"position": [0, 0, 1]}}, "waypoints"),
        ({"waypoints": [{"position": [0, 0]}]}, "3 numbers"),
        ({"waypoints": [{"position": [0.2, 0, float("nan")]}]}, "NaN"),
        ({"waypoints": [{"position": [0.2, 0, 1], "spin": 1}]}, "unknown keys"),
        ({"waypoints": [{"position": [0.2, 0, 0.05]}]}, "unreachable: altitude"),
        ({"waypoints": [{"position": [3.0, 0, 1]}]}, "unreachable in one segment"),
        ({"waypoints": [{"position": [0.2, 0, 1], "twist": [0, 0, 0]}]}, "6 numbers"),
    ],
)
def test_bad_course_files(tmp_path, content, msg):
    with pytest.raises(ValueError, match=msg):
        load_course(_write(tmp_path, content))


def test_toml_course(tmp_path):
    p = _write(tmp_path, '[start]\nposition = [0, 0, 1]\n[[waypoints]]\nposition = [0.3, 0.1, 1.1]\nyaw = 0.4\n',
               "c.toml")
    c = load_course(p)
    assert c.K == 1 and c.yaws[0] == pytest.approx(0.4)
    assert isinstance(Course.from_dict(c.to_dict()), Course)


def test_missing_course_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="course file"):
        load_course(tmp_path / "nope.json")
