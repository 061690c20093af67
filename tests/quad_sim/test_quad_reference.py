"""FlatReference: validation, Hermite resampling (exact on cubics), concatenation, builders."""
import numpy as np
import pytest

from quad_sim import FlatReference
from quad_sim import reference as refs


def cubic(t, k):
    """k-th derivative of a cubic in every axis."""
    c = np.array([[1.0, -2.0, 0.5, 0.3], [0.2, 1.0, -1.0, 0.7], [1.0, 0.0, 0.4, -0.2]])  # c[axis, power]
    t = np.asarray(t)[:, None]
    out = np.zeros((t.shape[0], 3))
    for j in range(k, 4):
        fac = np.prod(np.arange(j - k + 1, j + 1))
        out += fac * c[:, j] * t ** (j - k)
    return out


def yaw_quad(t, k):
    return [0.3 + 0.5 * t - 0.2 * t**2, 0.5 - 0.4 * t, -0.4 + 0 * t][k]


def test_resample_is_exact_on_cubics():
    ref = FlatReference.from_callables(np.linspace(0, 2, 11), cubic, yaw_quad)
    tq = np.sort(np.random.default_rng(0).uniform(0, 2, 200))
    r = ref.resample(tq)
    for k, name in enumerate(("x", "x_dot", "x_ddot", "x_dddot", "x_ddddot")):
        np.testing.assert_allclose(getattr(r, name), cubic(tq, k), atol=1e-12, err_msg=name)
    np.testing.assert_allclose(r.yaw, yaw_quad(tq, 0), atol=1e-13)
    np.testing.assert_allclose(r.yaw_dot, yaw_quad(tq, 1), atol=1e-13)
    np.testing.assert_allclose(r.yaw_ddot, yaw_quad(tq, 2), atol=1e-13)


def test_resample_converges_fourth_order_on_smooth_reference():
    errs = []
    for dt in (0.1, 0.05):
        ref = refs.figure_eight(dt=dt)
        tq = np.linspace(0, 6, 1237)
        errs.append(np.abs(ref.resample(tq).x - refs.figure_eight(dt=1e-3).resample(tq).x).max())
    assert errs[0] / errs[1] > 12  # O(h^4): ratio 16 for halving h


def test_validation_names_the_field():
    t = np.linspace(0, 1, 5)
    z3, z = np.zeros((5, 3)), np.zeros(5)
    FlatReference(t, z3, z3, z3, z3, z3, z, z)
    with pytest.raises(ValueError, match="x_dddot"):
        FlatReference(t, z3, z3, z3, np.zeros((4, 3)), z3, z, z)
    with pytest.raises(ValueError, match="yaw_dot"):
        FlatReference(t, z3, z3, z3, z3, z3, z, z3)
    with pytest.raises(ValueError, match="strictly increasing"):
        FlatReference(t[::-1], z3, z3, z3, z3, z3, z, z)
    bad = z3.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        FlatReference(t, bad, z3, z3, z3, z3, z, z)
    with pytest.raises(ValueError, match="lie in"):
        FlatReference(t, z3, z3, z3, z3, z3, z, z).resample(np.array([0.0, 1.5]))
    r = FlatReference(t, z3, z3, z3, z3, z3, z, 2 * t)
    np.testing.assert_allclose(r.yaw_ddot, 2.0)  # default: derivative of yaw_dot
    with pytest.raises(ValueError):
        r.x[0, 0] = 1.0  # read-only


def test_concatenate_lays_segments_end_to_end():
    a = refs.hover((0, 0, 1), T=1.0, dt=0.1)
    b = refs.hover((1, 0, 1), T=2.0, dt=0.5)
    c = FlatReference.concatenate([a, b])
    assert len(c) == len(a) + len(b) - 1
    np.testing.assert_allclose(c.t[-1], 3.0)
    assert np.all(np.diff(c.t) > 0)
    np.testing.assert_allclose(c.x[len(a):], b.x[1:])
    np.testing.assert_allclose(c.t[len(a) - 1], 1.0)


def test_standard_references_are_consistent():
    """The builders' derivative fields are the derivatives of their positions (finite differences)."""
    for ref in (refs.figure_eight(dt=1e-3), refs.circle(dt=1e-3)):
        h = ref.t[1] - ref.t[0]
        for lo, hi in (("x", "x_dot"), ("x_dot", "x_ddot"), ("x_ddot", "x_dddot"), ("x_dddot", "x_ddddot")):
            fd = (getattr(ref, lo)[2:] - getattr(ref, lo)[:-2]) / (2 * h)
            scale = np.abs(getattr(ref, hi)).max()
            np.testing.assert_allclose(fd, getattr(ref, hi)[1:-1], atol=1e-4 * scale, err_msg=hi)
        np.testing.assert_allclose((ref.yaw[2:] - ref.yaw[:-2]) / (2 * h), ref.yaw_dot[1:-1], atol=1e-4)
    c = refs.circle(radius=1.0, period=2.0)
    heading = np.arctan2(c.x_dot[:, 1], c.x_dot[:, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (c.yaw - heading))), 0.0, atol=1e-12)  # faces velocity
