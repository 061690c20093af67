import pytest
import torch

from se3gym.generator.losses import LossConfig, Multipliers, boundary_error, loss_terms, total_loss
from se3gym.generator.prior import flat_free
from se3gym.problem import Limits
from se3gym.trajectory import Boundary, TwistPolynomial, complete
from se3gym.geometry import metrics, se3

from _gen_helpers import problems

LIM = Limits()


def _plans(phase="MM", n=4, T=2.0, dtype=torch.float64):
    ps = problems("WC", phase, n, dtype=dtype)
    bd = ps.boundary()
    Tt = torch.full((n,), T, dtype=dtype)
    return complete(flat_free(bd, Tt, 3, 12), bd, Tt, 3), bd, ps.W


def test_terms_match_the_trajectory_functions(dtype):
    plan, bd, W = _plans(dtype=dtype)
    cfg = LossConfig(el_batch=2, n_steps=32)
    t = loss_terms(plan, bd, W, cfg, LIM)
    torch.testing.assert_close(t["energy"], plan.energy(W, 3))
    assert t["el"].shape == (2,)
    tau = torch.arange(1, 51, dtype=dtype) / 50
    E = plan[:2].el_residual(W[:2], 3, tau=tau)
    torch.testing.assert_close(t["el"], torch.einsum("bmi,bij,bmj->bm", E, W[:2], E).mean(-1))
    e = se3.log(se3.inverse(bd.relative()) @ plan.end_pose(32))
    torch.testing.assert_close(t["pose"], torch.einsum("bi,bij,bj->b", e, W, e))
    assert "bnd" not in t and set(t) == {"T", "energy", "el", "pose", "dyn"}


def test_exact_plan_has_zero_pose_term_and_known_energy():
    """W0 rest to rest, pure translation d: the prior is the quintic, J_3 = 720 b |d|^2 / T^5
    (docs/design.md), and it reaches the goal exactly."""
    a, b, T = 0.3, 2.0, 1.7
    W = metrics.W0(a, b, dtype=torch.float64).expand(1, 6, 6)
    d = torch.tensor([[0.4, -1.0, 0.7]], dtype=torch.float64)
    gT = torch.eye(4, dtype=torch.float64).repeat(1, 1, 1)
    gT[:, :3, 3] = d
    bd = Boundary(torch.eye(4, dtype=torch.float64).expand(1, 4, 4), gT)
    Tt = torch.full((1,), T, dtype=torch.float64)
    plan = complete(flat_free(bd, Tt, 3, 12), bd, Tt, 3)
    t = loss_terms(plan, bd, W, LossConfig(w_el=0.0, n_steps=16), LIM)
    torch.testing.assert_close(t["energy"], 720 * b * (d * d).sum(-1) / T ** 5, rtol=1e-9, atol=0)
    assert float(t["pose"]) < 1e-9  # Magnus-4 quadrature error only (16 steps)


def test_dyn_term_zero_inside_limits_and_quadratic_outside():
    plan, bd, W = _plans("RR", T=6.0)  # slow: inside the limits
    t = loss_terms(plan, bd, W, LossConfig(w_el=0.0), LIM)
    assert float(t["dyn"].max()) == 0.0
    fast = TwistPolynomial.from_normalized(2.0 * plan.normalized, plan.T)
    tight = Limits(omega_max=0.2, v_max=0.2, domega_max=0.2, dv_max=0.2)
    d1 = loss_terms(plan, bd, W, LossConfig(w_el=0.0), tight)["dyn"]
    d2 = loss_terms(fast, bd, W, LossConfig(w_el=0.0), tight)["dyn"]
    assert bool((d1 > 0).all()) and bool((d2 > 3.0 * d1).all())  # relu(.)^2 grows faster than linear


def test_switches_remove_terms():
    plan, bd, W = _plans()
    cfg = LossConfig(w_el=0.0, w_energy=0.0, use_pose=False, use_dyn=False)
    assert set(loss_terms(plan, bd, W, cfg, LIM)) == {"T"}
    assert "el" not in loss_terms(plan, bd, W, LossConfig(), LIM, with_el=False)


def test_boundary_error_only_for_unconstrained_variants():
    plan, bd, W = _plans()
    assert float(boundary_error(plan, bd, 3, LIM).max()) < 1e-18
    moved = TwistPolynomial.from_normalized(plan.normalized + 0.1, plan.T)
    assert bool((boundary_error(moved, bd, 3, LIM) > 1e-3).all())
    assert "bnd" in loss_terms(moved, bd, W, LossConfig(w_el=0.0), LIM, variant="soft")


def test_log_objective_is_scale_free():
    """Scaling one problem's objective by a constant does not change its gradient (log mode)."""
    plan, bd, W = _plans(n=2)
    cfg = LossConfig(w_el=0.0, use_pose=False, use_dyn=False)
    grads = []
    for scale in (1.0, 7.0):
        c = plan.normalized.clone().requires_grad_(True)
        p = TwistPolynomial.from_normalized(c, plan.T)
        t = loss_terms(p, bd, W, cfg, LIM)
        t["energy"], t["T"] = scale * t["energy"], scale * t["T"]
        loss, _ = total_loss(t, cfg, Multipliers(cfg))
        grads.append(torch.autograd.grad(loss, c)[0])
    torch.testing.assert_close(grads[0], grads[1])


def test_augmented_lagrangian_and_multiplier_update():
    cfg = LossConfig(lambda0={"pose": 2.0, "dyn": 1.0, "bnd": 0.0}, rho={"pose": 4.0, "dyn": 0.0, "bnd": 0.0},
                     eta={"pose": 10.0, "dyn": 1.0, "bnd": 1.0},
                     lambda_max={"pose": 5.0, "dyn": 1e3, "bnd": 1e3}, objective="linear", obj_scale=10.0)
    t = {"T": torch.tensor([1.0, 3.0]), "energy": torch.tensor([10.0, 30.0]), "pose": torch.tensor([0.1, 0.3]),
         "dyn": torch.tensor([0.0, 0.2])}
    m = Multipliers(cfg)
    loss, means = total_loss(t, cfg, m)
    obj = (20.0 + 50.0 * 2.0) / 10.0
    pose = (2.0 * 0.1 + 2.0 * 0.1 ** 2) / 2 + (2.0 * 0.3 + 2.0 * 0.3 ** 2) / 2
    dyn = 1.0 * 0.1
    assert abs(float(loss) - (obj + pose + dyn)) < 1e-5
    assert means["objective"] == pytest.approx(20.0 + 100.0)
    m.update({"pose": means["pose"], "dyn": means["dyn"]})
    assert m.values["pose"] == pytest.approx(4.0) and m.values["dyn"] == pytest.approx(1.1)
    m.update({"pose": 1.0})
    assert m.values["pose"] == 5.0  # clipped at lambda_max
    m2 = Multipliers(cfg, m.state_dict())
    assert m2.values == m.values


@pytest.mark.parametrize("kw", [{"objective": "sq"}, {"w_el": -1.0}, {"el_points": 0},
                                {"rho": {"pose": 1.0}}, {"el_every": 0}])
def test_bad_loss_config(kw):
    with pytest.raises(ValueError):
        LossConfig(**kw)
