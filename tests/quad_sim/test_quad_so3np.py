"""quad_sim.so3np (the numpy SO(3) helpers of the control loop) against the torch geometry core."""
import math

import mujoco
import numpy as np
import pytest
import torch

from quad_sim import so3np
from se3gym.geometry import hat, so3, vee


def rotvecs(rng, n):
    """Rotation vectors with angles spread over [0, π), plus tiny and near-π ones."""
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    th = np.concatenate([rng.uniform(0, math.pi - 1e-2, n - 8), [0.0, 1e-12, 1e-7, 1e-4, math.pi - 1e-3,
                                                                  math.pi - 1e-6, 1.0, 2.5]])
    return a * th[:, None]


@pytest.mark.parametrize("shape", [(), (1,), (7,), (2, 3)])
def test_hat_vee_match_torch(shape):
    rng = np.random.default_rng(0)
    w = rng.normal(size=shape + (3,))
    np.testing.assert_allclose(so3np.hat(w), hat(torch.from_numpy(w)).numpy(), rtol=0, atol=0)
    S = rng.normal(size=shape + (3, 3))  # not skew: both project onto the antisymmetric part
    np.testing.assert_allclose(so3np.vee(S), vee(torch.from_numpy(S)).numpy(), rtol=0, atol=1e-16)
    np.testing.assert_allclose(so3np.vee(so3np.hat(w)), w, rtol=0, atol=0)


def test_cross_matches_numpy_single_and_batched():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(so3np.cross(a, b), np.cross(a, b), atol=1e-15)
    np.testing.assert_allclose(so3np.cross(a[0], b[0]), np.cross(a[0], b[0]), atol=1e-15)
    np.testing.assert_allclose(so3np.cross(a[0], b[0]), so3np.hat(a[0]) @ b[0], atol=1e-15)


def test_exp_log_match_torch():
    w = rotvecs(np.random.default_rng(2), 64)
    R_t = so3.exp(torch.from_numpy(w)).numpy()
    R = so3np.exp(w)
    np.testing.assert_allclose(R, R_t, atol=1e-15)
    np.testing.assert_allclose(so3np.log(R), so3.log(torch.from_numpy(R)).numpy(), atol=1e-12)
    np.testing.assert_allclose(so3np.log(R), w, atol=1e-9)  # 1e-9: near-π angles lose ~eps/(π−θ)
    np.testing.assert_allclose(so3np.angle(R), np.linalg.norm(w, axis=1), atol=1e-9)
    np.testing.assert_allclose(so3np.exp(w[0]), R[0], atol=0)  # single vector, same numbers


def test_quaternion_round_trip_and_mujoco_convention():
    R = so3np.exp(rotvecs(np.random.default_rng(3), 40))
    q = so3np.R_to_quat_wxyz(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(so3np.quat_wxyz_to_R(q), R, atol=1e-14)
    for qi, Ri in zip(q, R):  # MuJoCo's quaternions are wxyz: same matrix from its own routine
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, qi)
        np.testing.assert_allclose(m.reshape(3, 3), Ri, atol=1e-14)
