"""The small numpy home of the SO(3) formulas the per-step control law needs.

The geometry core (``se3gym.geometry``) is torch, which costs 10-150 µs per call on tiny tensors;
a 500 Hz single-vehicle loop cannot afford that, so these few formulas are kept here in numpy with a
parity test against the torch ones (``tests/quad_sim/test_quad_so3np.py``). Nothing else in quad_sim
re-implements them.

All functions take any leading dims ``...``; float64 in, float64 out.
"""
from __future__ import annotations

import numpy as np

__all__ = ["hat", "vee", "cross", "exp", "log", "angle", "quat_wxyz_to_R", "R_to_quat_wxyz"]


def hat(w: np.ndarray) -> np.ndarray:
    """(..., 3) vector -> (..., 3, 3) skew matrix with ``hat(w) @ u = w × u``."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def vee(S: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3), read from the antisymmetric part (a non-skew input is projected)."""
    S = np.asarray(S, dtype=float)
    if S.ndim == 2:  # the per-step path: Python floats beat 8 numpy calls
        (_, s01, s02), (s10, _, s12), (s20, s21, _) = S.tolist()
        return np.array((0.5 * (s21 - s12), 0.5 * (s02 - s20), 0.5 * (s10 - s01)))
    out = np.empty(S.shape[:-1])
    out[..., 0] = S[..., 2, 1] - S[..., 1, 2]
    out[..., 1] = S[..., 0, 2] - S[..., 2, 0]
    out[..., 2] = S[..., 1, 0] - S[..., 0, 1]
    out *= 0.5
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3) × (..., 3) -> (..., 3); several times faster than ``np.cross`` on small arrays."""
    if a.ndim == 1 and b.ndim == 1:  # the per-step path: Python floats beat 6 numpy calls
        a0, a1, a2 = a.tolist()
        b0, b1, b2 = b.tolist()
        return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), -1)


def exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) rotation vector [rad] -> (..., 3, 3) rotation matrix."""
    w = np.asarray(w, dtype=float)
    th2 = np.sum(w * w, -1)
    small = th2 < 1e-8  # Taylor branch: 1 - θ²/6 and 1/2 - θ²/24 are exact to 1e-16 there
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    # (1 - cos θ)/θ² written as 2 sin²(θ/2)/θ² (no cancellation)
    b = np.where(small, 0.5 - th2 / 24.0, 2.0 * np.sin(0.5 * th) ** 2 / np.where(small, 1.0, th2))
    K = hat(w)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 3) rotation vector with angle in [0, π]."""
    R = np.asarray(R, dtype=float)
    cos = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    s = vee(R)  # = sin θ · axis
    sin = np.linalg.norm(s, axis=-1)
    th = np.arctan2(sin, cos)  # accurate at both ends, unlike arccos
    small = th < 1e-6  # θ/sin θ = 1 + θ²/6 there
    far = th > np.pi - 1e-3  # near π the antisymmetric part vanishes: take the axis from R + Rᵀ
    fac = np.where(small, 1.0 + th * th / 6.0, th / np.where(small | (sin == 0), 1.0, sin))
    out = fac[..., None] * s
    if np.any(far):
        c_pi = np.where(far, cos, -1.0)  # placeholder c = -1 keeps rows off this branch finite
        B = 0.5 * (R + np.swapaxes(R, -1, -2)) - c_pi[..., None, None] * np.eye(3)  # (1 - c) a aᵀ
        d = np.diagonal(B, axis1=-2, axis2=-1)
        i = np.argmax(d, -1)
        col = np.take_along_axis(B, i[..., None, None].repeat(3, -1), -2)[..., 0, :]
        n = np.linalg.norm(col, axis=-1, keepdims=True)
        axis = col / np.where(n > 0, n, 1.0)
        sign = np.where(np.sum(axis * s, -1) < 0, -1.0, 1.0)
        out = np.where(far[..., None], (th * sign)[..., None] * axis, out)
    return out


def angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (...) rotation angle [rad] in [0, π], accurate near 0 and π."""
    return np.linalg.norm(log(R), axis=-1)


def quat_wxyz_to_R(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternion (w, x, y, z), normalised here -> (..., 3, 3) rotation matrix."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        -2,
    )


def R_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 4) unit quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: each entry is read from the largest of 1 + tr R and 1 + 2 R_ii − tr R, so
    no branch divides by a small number (rotations near π included).
    """
    R = np.asarray(R, dtype=float)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    a21, a02, a10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    cand = np.stack((tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]), -1)
    k = np.argmax(cand, -1)
    r = np.sqrt(np.maximum(1.0 + 2.0 * np.take_along_axis(cand, k[..., None], -1)[..., 0] - tr, 1e-300))
    # 4 q_k^2 = r^2; the other entries are (pair sums or differences) / r, all times 1/2
    q0 = np.stack((r * r, a21, a02, a10), -1)
    q1 = np.stack((a21, r * r, s01, s02), -1)
    q2 = np.stack((a02, s01, r * r, s12), -1)
    q3 = np.stack((a10, s02, s12, r * r), -1)
    q = np.choose(k[..., None], (q0, q1, q2, q3)) / (2.0 * r[..., None])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)
