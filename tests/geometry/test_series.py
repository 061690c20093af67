"""The series switch table: accuracy of value and d/dt of every coefficient, in each dtype."""
import pytest
import torch

from se3gym.geometry import _series

mp = pytest.importorskip("mpmath")
from se3gym.geometry import _measure  # noqa: E402  (needs mpmath)

BOUND = {torch.float32: (1e-6, 5e-5), torch.float64: (1e-14, 1e-12)}


@pytest.mark.parametrize("kind", sorted(_series.SWITCH))
def test_switch_table_accuracy(kind, dtype):
    t = _measure.grid(kind, dtype, n=150)
    t_s = _series.SWITCH[kind][dtype][0]
    t = torch.cat((t, torch.tensor([t_s * (1 - 1e-6), t_s * (1 + 1e-6)], dtype=torch.float64).to(dtype)))
    t = t[t <= _measure._T_MAX.get(kind, 10.0)].sort().values
    ev, ed = _measure.errors(kind, t, _series.SWITCH[kind][dtype], _measure.reference(kind, t))
    bv, bd = BOUND[dtype]
    assert ev <= bv and ed <= bd, (kind, ev, ed)


def test_bad_switch_is_detected():
    """A closed form used down to tiny angles fails the same bounds (the test can fail)."""
    t = _measure.grid("q3", torch.float64, n=150)
    ev, ed = _measure.errors("q3", t, (1e-8, 1), _measure.reference("q3", t))
    assert max(ev, ed) > 1e-6


def test_taylor_coefficients_exact():
    """Leading coefficients against hand-derived values."""
    tab = _series.TAYLOR
    assert tab["sinc"][:3] == pytest.approx((1, -1 / 6, 1 / 120))
    assert tab["cosc"][:3] == pytest.approx((1 / 2, -1 / 24, 1 / 720))
    assert tab["sinc3"][:3] == pytest.approx((1 / 6, -1 / 120, 1 / 5040))
    assert tab["cosc4"][:3] == pytest.approx((1 / 24, -1 / 720, 1 / 40320))
    assert tab["q3"][:3] == pytest.approx((1 / 120, -1 / 2520, 1 / 120960))
    assert tab["jinv"][:3] == pytest.approx((1 / 12, 1 / 720, 1 / 30240))
    assert tab["log_scale"][:3] == pytest.approx((1, 1 / 6, 3 / 40))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", ["sinc", "cosc", "sinc3", "cosc4", "q3", "jinv"])
def test_horner_equals_evaluate(kind, dtype):
    """The one-plane Horner form (se3.exp's hot path) agrees with the batched evaluation, on both
    sides of the switch point, with finite gradients at zero."""
    t = torch.cat((torch.zeros(1), torch.logspace(-12, 0.9, 400))).to(dtype)
    ref = _series.evaluate(kind, t)
    got = _series.horner(kind, t)
    eps = torch.finfo(dtype).eps
    assert float(((got - ref).abs() / ref.abs().clamp_min(1e-30)).max()) <= 8 * eps
    x = t.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(_series.horner(kind, x).sum(), x)
    assert bool(torch.isfinite(g).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", ["sinc", "cosc", "sinc3"])
def test_horner_shortcut_below_the_switch_point(kind, dtype):
    """Where every t is below the switch point (the integrators' small steps) horner skips the
    closed form: the same values as on a mixed input, and under autograd and vmap the same too."""
    t_s = _series.SWITCH[kind][dtype][0]
    small = torch.linspace(0.0, 0.99 * t_s, 50, dtype=dtype)
    mixed = torch.cat((small, torch.tensor([2.0 * t_s, 5.0], dtype=dtype)))
    eps = torch.finfo(dtype).eps  # the shortcut may drop series terms below a quarter ulp
    torch.testing.assert_close(_series.horner(kind, small), _series.horner(kind, mixed)[:50], rtol=eps, atol=0)
    x, y = small.clone().requires_grad_(True), mixed.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(_series.horner(kind, x).sum(), x)
    (g_mixed,) = torch.autograd.grad(_series.horner(kind, y).sum(), y)
    torch.testing.assert_close(g, g_mixed[:50], rtol=0, atol=0)
    batched = torch.func.vmap(lambda v: _series.horner(kind, v))(mixed.reshape(2, 26))
    torch.testing.assert_close(batched.reshape(-1), _series.horner(kind, mixed), rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", ["sinc", "cosc", "sinc3", "cosc4", "q3", "jinv"])
def test_horner_drops_only_negligible_terms(kind, dtype):
    """Below the switch point horner evaluates only the terms ``t_max`` needs: fewer for small
    steps, and the value within an ulp of the full series everywhere up to ``t_max``."""
    t_s, n = _series.SWITCH[kind][dtype]
    counts = []
    for t_max in (1e-6, 1e-3, 1e-2, 0.1 * t_s, 0.99 * t_s):
        t = torch.linspace(0.0, t_max, 200, dtype=dtype)
        k = _series._terms(kind, dtype, t_max)
        counts.append(k)
        full = _series.series(kind, t.double(), n)  # the full series, float64
        got = _series.horner(kind, t).double()
        assert float(((got - full).abs() / full.abs()).max()) <= 1.5 * torch.finfo(dtype).eps
    assert counts == sorted(counts) and counts[0] < n and counts[-1] <= n
