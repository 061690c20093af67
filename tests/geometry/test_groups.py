"""SO(3) and SE(3): exp/log against independent oracles, branches, axioms, shapes, gradients."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.autograd import gradcheck
from torch.func import jvp

from se3gym.geometry import Ad, _series, ad, bracket, coad, hat, se3, so3, vee

TOL = {torch.float32: dict(atol=2e-6, rtol=2e-6), torch.float64: dict(atol=1e-13, rtol=1e-13)}
SHAPES = [(), (1,), (7,), (2, 3)]


def axes(n, gen, dtype=torch.float64):
    a = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return (a / a.norm(dim=-1, keepdim=True)).to(dtype)


def switch_angles(dtype):
    """Angles on both sides of every series switch point of this dtype, tiny ones, and large ones."""
    th = [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.1, 0.5, 1.0, 2.0, 3.0, math.pi - 1e-3, 4.0, 7.0]
    for kind, per_dtype in _series.SWITCH.items():
        if kind == "log_scale":
            continue
        t_s = per_dtype[dtype][0]
        th += [math.sqrt(t_s) * (1 - 1e-4), math.sqrt(t_s) * (1 + 1e-4)]
    return torch.tensor(sorted(th), dtype=torch.float64)


def rotvecs(dtype, gen, max_angle=None):
    th = switch_angles(dtype)
    if max_angle is not None:
        th = th[th < max_angle]
    a = axes(len(th), gen)
    return (th[:, None] * a).to(dtype)


# ------------------------------------------------------------------------- exp vs oracles

def test_so3_exp_matches_matrix_exp_and_scipy(dtype, gen):
    w = rotvecs(dtype, gen)
    R = so3.exp(w)
    torch.testing.assert_close(R, torch.linalg.matrix_exp(hat(w)), **TOL[dtype])
    R_sp = Rotation.from_rotvec(w.double().numpy()).as_matrix()
    torch.testing.assert_close(R.double(), torch.from_numpy(R_sp), **TOL[dtype])


def test_se3_exp_matches_matrix_exp(dtype, gen):
    w = rotvecs(dtype, gen)
    v = torch.randn(len(w), 3, generator=gen, dtype=torch.float64).to(dtype)
    xi = torch.cat((w, v), -1)
    g = se3.exp(xi)
    torch.testing.assert_close(g, torch.linalg.matrix_exp(hat(xi)), atol=TOL[dtype]["atol"] * 8,
                               rtol=TOL[dtype]["rtol"] * 8)


# ------------------------------------------------------------------------- log and round trips

def test_so3_log_round_trips(dtype, gen):
    w = rotvecs(dtype, gen, max_angle=math.pi - 1e-4)
    torch.testing.assert_close(so3.log(so3.exp(w)), w, **{k: 4 * x for k, x in TOL[dtype].items()})
    R = torch.from_numpy(Rotation.random(200, random_state=0).as_matrix()).to(dtype)
    torch.testing.assert_close(so3.exp(so3.log(R)), R, **{k: 4 * x for k, x in TOL[dtype].items()})
    rv = torch.from_numpy(Rotation.from_matrix(R.double().numpy()).as_rotvec())
    torch.testing.assert_close(so3.log(R).double(), rv, atol=1e-5 if dtype == torch.float32 else 1e-12,
                               rtol=0)


def test_se3_log_round_trips(dtype, gen):
    w = rotvecs(dtype, gen, max_angle=math.pi - 1e-4)
    v = torch.randn(len(w), 3, generator=gen, dtype=torch.float64).to(dtype)
    xi = torch.cat((w, v), -1)
    tol = {k: 8 * x for k, x in TOL[dtype].items()}
    torch.testing.assert_close(se3.log(se3.exp(xi)), xi, **tol)
    R = torch.from_numpy(Rotation.random(100, random_state=1).as_matrix())
    g = torch.eye(4, dtype=torch.float64).repeat(100, 1, 1)
    g[:, :3, :3], g[:, :3, 3] = R, 3 * torch.randn(100, 3, generator=gen, dtype=torch.float64)
    g = g.to(dtype)
    torch.testing.assert_close(se3.exp(se3.log(g)), g, **tol)
    # matrix_exp of the log is an independent check of the V^-1 part
    torch.testing.assert_close(torch.linalg.matrix_exp(hat(se3.log(g))), g, **tol)


@pytest.mark.parametrize("eps", [1e-7, 1e-9, 1e-12, 0.0])
def test_log_near_pi_float64(eps, gen):
    theta = math.pi - eps
    u = axes(50, gen)
    w = theta * u
    R = so3.exp(w)
    lw = so3.log(R)
    if eps > 0:
        torch.testing.assert_close(lw, w, atol=1e-12, rtol=0)
    else:  # at pi both signs are logarithms
        torch.testing.assert_close(lw.norm(dim=-1), torch.full((50,), math.pi, dtype=torch.float64))
        torch.testing.assert_close(so3.exp(lw), R, atol=1e-14, rtol=0)


def test_log_near_pi_float32_is_sane(gen):
    u = axes(200, gen)
    R = so3.exp(((math.pi - 1e-7) * u)).float()
    lw = so3.log(R)
    assert torch.isfinite(lw).all()
    assert (lw.norm(dim=-1) <= math.pi + 1e-5).all()
    torch.testing.assert_close(so3.exp(lw), R, atol=2e-6, rtol=0)
    # up to the sign ambiguity at pi, the vector is the rotation's
    err = torch.minimum((lw.double() - math.pi * u).norm(dim=-1), (lw.double() + math.pi * u).norm(dim=-1))
    assert err.max() < 1e-5


def test_log_pi_switch_both_sides(dtype, gen):
    c0 = so3.LOG_PI_SWITCH[dtype]
    u = axes(20, gen)
    for theta in (math.acos(c0) - 1e-4, math.acos(c0) + 1e-4):
        w = (theta * u).to(dtype)
        torch.testing.assert_close(so3.log(so3.exp(w)), w, **{k: 4 * x for k, x in TOL[dtype].items()})


# ------------------------------------------------------------------------- group structure

def test_group_axioms(dtype, gen):
    xi = torch.randn(3, 5, 6, generator=gen, dtype=torch.float64).to(dtype)
    g1, g2, g3 = se3.exp(xi)
    eye = torch.eye(4, dtype=dtype).expand(5, 4, 4)
    tol = {k: 10 * x for k, x in TOL[dtype].items()}
    se3.check_pose(g1 @ g2)  # closure
    torch.testing.assert_close(g1 @ se3.inverse(g1), eye, **tol)
    torch.testing.assert_close(se3.inverse(g1) @ g1, eye, **tol)
    torch.testing.assert_close(se3.inverse(g1), torch.linalg.inv(g1), **tol)
    torch.testing.assert_close((g1 @ g2) @ g3, g1 @ (g2 @ g3), **tol)
    torch.testing.assert_close(se3.exp(torch.zeros(6, dtype=dtype)), torch.eye(4, dtype=dtype))
    assert (se3.log(torch.eye(4, dtype=dtype)) == 0).all()
    # one-parameter subgroup: exp(s x) exp(t x) = exp((s + t) x)
    torch.testing.assert_close(se3.exp(0.3 * xi[0]) @ se3.exp(0.5 * xi[0]), se3.exp(0.8 * xi[0]), **tol)


def test_adjoint_identities(gen):
    xi = torch.randn(2, 8, 6, generator=gen, dtype=torch.float64)
    g1, g2 = se3.exp(xi)
    y = torch.randn(8, 6, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(Ad(se3.exp(xi[0])), torch.linalg.matrix_exp(ad(xi[0])))
    torch.testing.assert_close(Ad(g1 @ g2), Ad(g1) @ Ad(g2))
    torch.testing.assert_close(Ad(se3.inverse(g1)), torch.linalg.inv(Ad(g1)))
    lhs = (Ad(g1) @ y[..., None])[..., 0]
    torch.testing.assert_close(lhs, vee(g1 @ hat(y) @ se3.inverse(g1)))


def test_derivative_of_exp_is_hat(gen):
    """d/dt exp(t x) = exp(t x) hat(x), and the left Jacobian: d exp(x + s y)/ds = hat(J_l y) exp(x)."""
    x = torch.randn(6, generator=gen, dtype=torch.float64)
    y = torch.randn(6, generator=gen, dtype=torch.float64)
    for t in (0.0, 0.4, 1.7):
        _, d = jvp(lambda s: se3.exp(s * x), (torch.tensor(t, dtype=torch.float64),),
                   (torch.tensor(1.0, dtype=torch.float64),))
        torch.testing.assert_close(d, se3.exp(t * x) @ hat(x))
    for x_ in (x, 1e-7 * x, torch.zeros(6, dtype=torch.float64)):
        _, d = jvp(se3.exp, (x_,), (y,))
        torch.testing.assert_close(d, hat(se3.left_jacobian(x_) @ y) @ se3.exp(x_))
        _, d3 = jvp(so3.exp, (x_[:3],), (y[:3],))
        torch.testing.assert_close(d3, hat(so3.left_jacobian(x_[:3]) @ y[:3]) @ so3.exp(x_[:3]))


def test_jacobians_against_block_matrix_exp(dtype, gen):
    """J_l = sum ad^k/(k+1)! is the top-right block of expm([[ad, I], [0, 0]])."""
    w = rotvecs(dtype, gen, max_angle=3.0)
    v = torch.randn(len(w), 3, generator=gen, dtype=torch.float64).to(dtype)
    xi = torch.cat((w, v), -1)
    n = len(xi)
    A = torch.zeros(n, 12, 12, dtype=torch.float64)
    A[:, :6, :6], A[:, :6, 6:] = ad(xi.double()), torch.eye(6, dtype=torch.float64)
    J_ref = torch.linalg.matrix_exp(A)[:, :6, 6:]
    tol = dict(atol=2e-5, rtol=2e-5) if dtype == torch.float32 else dict(atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(se3.left_jacobian(xi).double(), J_ref, **tol)
    torch.testing.assert_close(se3.V(w).double(), J_ref[:, :3, :3], **tol)
    eye = torch.eye(3, dtype=dtype).expand(n, 3, 3)
    torch.testing.assert_close(se3.V_inv(w) @ se3.V(w), eye, **tol)


# ------------------------------------------------------------------------- shapes and batching

@pytest.mark.parametrize("shape", SHAPES)
def test_batch_shapes_and_looping(shape, dtype, gen):
    xi = torch.randn(shape + (6,), generator=gen, dtype=torch.float64).to(dtype)
    g = se3.exp(xi)
    assert g.shape == shape + (4, 4) and g.dtype == dtype
    assert se3.log(g).shape == shape + (6,)
    assert so3.exp(xi[..., :3]).shape == shape + (3, 3)
    assert so3.log(g[..., :3, :3]).shape == shape + (3,)
    assert se3.left_jacobian(xi).shape == shape + (6, 6)
    assert se3.inverse(g).shape == shape + (4, 4)
    assert se3.is_pose(g).shape == shape and bool(se3.is_pose(g).all())
    flat = xi.reshape(-1, 6)
    looped = torch.stack([se3.exp(x) for x in flat]).reshape(shape + (4, 4))
    torch.testing.assert_close(g, looped)  # up to BLAS rounding of batched matmuls
    looped_log = torch.stack([se3.log(h) for h in g.reshape(-1, 4, 4)]).reshape(shape + (6,))
    torch.testing.assert_close(se3.log(g), looped_log)


# ------------------------------------------------------------------------- gradients

@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-4, 0.3, 2.0])
def test_gradcheck(scale, gen):
    x = (scale * torch.randn(6, generator=gen, dtype=torch.float64)).requires_grad_(True)
    assert gradcheck(se3.exp, (x,))
    assert gradcheck(so3.exp, (x[:3].detach().clone().requires_grad_(True),))
    assert gradcheck(se3.left_jacobian, (x,))
    assert gradcheck(lambda z: se3.log(se3.exp(z)), (x,))
    g = se3.exp(x.detach()).requires_grad_(True)
    assert gradcheck(lambda h: se3.log(h, check=False), (g,))


def test_gradcheck_log_near_pi(gen):
    u = axes(1, gen)[0]
    R = so3.exp((math.pi - 1e-3) * u).requires_grad_(True)
    assert gradcheck(lambda M: so3.log(M, check=False), (R,))


def test_finite_gradients_at_identity(dtype):
    x = torch.zeros(6, dtype=dtype, requires_grad=True)
    (gx,) = torch.autograd.grad(se3.log(se3.exp(x)).sum(), x)
    torch.testing.assert_close(gx, torch.ones(6, dtype=dtype))  # d log(exp(x))/dx = I
    for f in (se3.exp, se3.left_jacobian, lambda z: so3.left_jacobian_inv(z[:3])):
        (gf,) = torch.autograd.grad(f(x).pow(2).sum() + f(x).sum(), x)
        assert torch.isfinite(gf).all()
    g = torch.eye(4, dtype=dtype, requires_grad=True)
    (gg,) = torch.autograd.grad(se3.log(g).pow(2).sum() + se3.log(g).sum(), g)
    assert torch.isfinite(gg).all()


# ------------------------------------------------------------------------- checks and sampling

def test_check_pose_rejects_bad_input():
    g = torch.eye(4, dtype=torch.float64)
    se3.check_pose(g)
    bad = {
        "orthonormal": g.clone().index_put_((torch.tensor(0), torch.tensor(0)), torch.tensor(1.1, dtype=torch.float64)),
        "det": torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=torch.float64)),
        "last row": g.clone().index_put_((torch.tensor(3), torch.tensor(0)), torch.tensor(0.5, dtype=torch.float64)),
        "NaN": torch.full((4, 4), float("nan"), dtype=torch.float64),
        "shape": torch.eye(3, dtype=torch.float64),
    }
    for why, G in bad.items():
        with pytest.raises(ValueError, match={"orthonormal": "orthonormal", "det": "det",
                                              "last row": "last row", "NaN": "NaN",
                                              "shape": "shape"}[why]):
            se3.check_pose(G)
        assert why == "shape" or not bool(se3.is_pose(G))
    with pytest.raises(ValueError, match="orthonormal"):
        se3.log(bad["orthonormal"])
    with pytest.raises(ValueError, match="float32 or float64"):
        se3.check_pose(torch.eye(4, dtype=torch.int64))


def test_exp_rejects_bad_twists():
    with pytest.raises(ValueError, match="NaN"):
        se3.exp(torch.tensor([0.0, float("nan"), 0, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        se3.exp(torch.zeros(5))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        so3.exp(torch.zeros(4))
    with pytest.raises(ValueError, match="torch.Tensor"):
        se3.exp(np.zeros(6))


def test_sample_uniform_is_haar(gen):
    R = so3.sample_uniform(20000, gen)
    assert bool(so3.is_rotation(R).all())
    tr = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    # Haar moments on SO(3): E[tr R] = 0, E[(tr R)^2] = 1; E[R] = 0
    assert abs(float(tr.mean())) < 0.03 and abs(float((tr * tr).mean()) - 1.0) < 0.05
    assert float(R.mean(0).abs().max()) < 0.02
    assert so3.sample_uniform((2, 3), dtype=torch.float32).shape == (2, 3, 3, 3)


def test_lie_algebra_operators(gen):
    x, y, z = torch.randn(3, 9, 6, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(vee(hat(x)), x)
    torch.testing.assert_close(vee(hat(x[:, :3])), x[:, :3])
    # bracket = matrix commutator of hats = ad(x) y, and the Jacobi identity
    torch.testing.assert_close(hat(bracket(x, y)), hat(x) @ hat(y) - hat(y) @ hat(x))
    torch.testing.assert_close((ad(x) @ y[..., None])[..., 0], bracket(x, y))
    jac = bracket(x, bracket(y, z)) + bracket(y, bracket(z, x)) + bracket(z, bracket(x, y))
    torch.testing.assert_close(jac, torch.zeros_like(jac))
    mu = torch.randn(9, 6, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(coad(x, mu), (ad(x).transpose(-1, -2) @ mu[..., None])[..., 0])


def test_jacobian_of_log_exp_is_identity_across_switches(dtype, gen):
    """d log(exp(xi))/d xi = I on both sides of every switch point: the gradients are accurate."""
    w = rotvecs(dtype, gen, max_angle=math.pi - 1e-2)
    v = torch.randn(len(w), 3, generator=gen, dtype=torch.float64).to(dtype)
    xi = torch.cat((w, v), -1)
    J = torch.func.vmap(torch.func.jacrev(lambda z: se3._log(se3._exp(z))))(xi)
    eye = torch.eye(6, dtype=dtype).expand_as(J)
    tol = dict(atol=2e-4, rtol=0) if dtype == torch.float32 else dict(atol=1e-10, rtol=0)
    torch.testing.assert_close(J, eye, **tol)
