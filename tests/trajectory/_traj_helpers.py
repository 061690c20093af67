"""Test helpers: exact polynomial arithmetic on normalised twist coefficients (numpy, float64)."""
from __future__ import annotations

import numpy as np
import torch
from numpy.polynomial import polynomial as P


def cross(u: list, v: list) -> list:
    """Cross product of 3-vectors of polynomial coefficient arrays."""
    return [P.polysub(P.polymul(u[(i + 1) % 3], v[(i + 2) % 3]), P.polymul(u[(i + 2) % 3], v[(i + 1) % 3]))
            for i in range(3)]


def add(*us: list) -> list:
    out = us[0]
    for u in us[1:]:
        out = [P.polyadd(a, b) for a, b in zip(out, u)]
    return out


def bracket(x: list, y: list) -> list:
    """se(3) bracket of 6-vectors of polynomials: (wx × wy, wx × vy − wy × vx)."""
    return cross(x[:3], y[:3]) + add(cross(x[:3], y[3:]), [-c for c in cross(y[:3], x[3:])])


def to_list(a: np.ndarray) -> list:
    return [np.array(a[i], dtype=np.float64) for i in range(6)]


def to_array(x: list, n: int | None = None) -> np.ndarray:
    n = max(len(c) for c in x) if n is None else n
    out = np.zeros((6, n))
    for i, c in enumerate(x):
        c = np.trim_zeros(np.asarray(c), "b") if np.any(c) else np.zeros(1)
        out[i, :len(c)] = c
    return out


def variation(a: np.ndarray, p: np.ndarray, T: float, s: int) -> tuple[np.ndarray, np.ndarray]:
    """For xi = sum a_j tau^j and z(t) = (t (T - t))^s p(tau): normalised coefficients of z and of
    delta xi = z_dot + [xi, z] (t = T tau, d/dt = d/dtau / T)."""
    bump = P.polypow([0.0, T * T, -T * T], s)  # (t (T - t))^s with t = T tau
    z = [P.polymul(bump, p[i]) for i in range(6)]
    zdot = [P.polyder(c) / T for c in z]
    dxi = add(zdot, bracket(to_list(a), z))
    return to_array(z), to_array(dxi)


def tensor(x: np.ndarray, dtype=torch.float64) -> torch.Tensor:
    return torch.as_tensor(x, dtype=dtype)
