"""Sampled flat-output references for the quadrotor, and a few standard ones.

A :class:`FlatReference` holds the flat outputs (position and its first four derivatives, heading
and its first two derivatives) sampled at increasing times. ``resample`` moves it onto the control
grid with cubic Hermite interpolation (each field with its own derivative as slope, so a reference
sampled at 100 Hz interpolates to O(h^4) on a 500 Hz grid).
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable, Sequence

import numpy as np

from quad_sim._loop import kernel

__all__ = ["FlatReference", "hover", "step", "min_jerk", "figure_eight", "circle"]

_VEC = ("x", "x_dot", "x_ddot", "x_dddot", "x_ddddot")
_SCAL = ("yaw", "yaw_dot", "yaw_ddot")


def _hermite(t: np.ndarray, y: np.ndarray, dy: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples y (N, ...) with slopes dy at times t (N,) onto tq."""
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    h = t[i + 1] - t[i]
    s = (tq - t[i]) / h
    shp = (-1,) + (1,) * (y.ndim - 1)
    s, h = s.reshape(shp), h.reshape(shp)
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * y[i] + (s3 - 2 * s2 + s) * h * dy[i]
            + (-2 * s3 + 3 * s2) * y[i + 1] + (s3 - s2) * h * dy[i + 1])


#: Columns of a packed reference (x, x_dot, x_ddot, x_dddot, x_ddddot, yaw, yaw_dot, yaw_ddot):
#: cubic Hermite where the next derivative is there, linear for the last of each chain.
_HERMITE_COLUMNS = np.array([True] * 12 + [False] * 3 + [True, True, False])
_resample_kernel = kernel("hermite_resample")


def _linear(t: np.ndarray, y: np.ndarray, tq: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    s = ((tq - t[i]) / (t[i + 1] - t[i])).reshape((-1,) + (1,) * (y.ndim - 1))
    return (1 - s) * y[i] + s * y[i + 1]


@dataclass(frozen=True)
class FlatReference:
    """Flat outputs sampled at times ``t`` (all float64, read-only).

    Attributes:
        t: (N,) strictly increasing times [s], N >= 2.
        x, x_dot, x_ddot, x_dddot, x_ddddot: (N, 3) world position [m] and its derivatives
            [m/s], [m/s^2], [m/s^3], [m/s^4].
        yaw, yaw_dot: (N,) heading [rad] and its rate [rad/s].
        yaw_ddot: (N,) heading acceleration [rad/s^2]; if omitted, the finite-difference derivative
            of ``yaw_dot`` (``np.gradient``; exactly 0 for a constant rate).
    """

    t: np.ndarray
    x: np.ndarray
    x_dot: np.ndarray
    x_ddot: np.ndarray
    x_dddot: np.ndarray
    x_ddddot: np.ndarray
    yaw: np.ndarray
    yaw_dot: np.ndarray
    yaw_ddot: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.array(self.t, dtype=float)
        if t.ndim != 1 or t.shape[0] < 2:
            raise ValueError(f"FlatReference.t must have shape (N,) with N >= 2, got {t.shape}")
        if not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
            raise ValueError("FlatReference.t must be finite and strictly increasing")
        object.__setattr__(self, "t", t)
        n = t.shape[0]
        names = _VEC + _SCAL if self.yaw_ddot is not None else _VEC + _SCAL[:2]
        for name in names:
            a = np.array(getattr(self, name), dtype=float)
            want = (n, 3) if name in _VEC else (n,)
            if a.shape != want:
                raise ValueError(f"FlatReference.{name} must have shape {want}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"FlatReference.{name} contains NaN or Inf")
            object.__setattr__(self, name, a)
        if self.yaw_ddot is None:
            object.__setattr__(self, "yaw_ddot", np.gradient(self.yaw_dot, t))
        for f in fields(self):
            getattr(self, f.name).setflags(write=False)

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def duration(self) -> float:
        """t[-1] − t[0] [s]."""
        return float(self.t[-1] - self.t[0])

    def resample(self, t_new: np.ndarray) -> "FlatReference":
        """The reference at times ``t_new`` (M,) inside [t[0], t[-1]]; cubic Hermite per field."""
        tq = np.asarray(t_new, dtype=float)
        if tq.ndim != 1 or tq.shape[0] < 2:
            raise ValueError(f"t_new must have shape (M,) with M >= 2, got {tq.shape}")
        tol = 1e-9 * max(1.0, abs(self.t[-1]))
        if tq.min() < self.t[0] - tol or tq.max() > self.t[-1] + tol:
            raise ValueError(f"t_new must lie in [{self.t[0]}, {self.t[-1]}], got [{tq.min()}, {tq.max()}]")
        if _resample_kernel is not None:  # the same formulas for all 18 columns in one compiled pass
            Y = np.concatenate([getattr(self, n).reshape(len(self.t), -1) for n in _VEC + _SCAL], axis=1)
            dY = np.concatenate([getattr(self, n).reshape(len(self.t), -1) for n in _VEC[1:]]
                                + [np.zeros((len(self.t), 3)), self.yaw_dot[:, None], self.yaw_ddot[:, None],
                                   np.zeros((len(self.t), 1))], axis=1)
            out = np.empty((tq.shape[0], 18))
            _resample_kernel(self.t, Y, dY, _HERMITE_COLUMNS, tq, out)
            return FlatReference(tq, *(out[:, 3 * k : 3 * k + 3] for k in range(5)), out[:, 15], out[:, 16], out[:, 17])
        out = {"t": tq}
        chain = _VEC + (None,)
        for a, b in zip(chain[:-1], chain[1:]):
            y = getattr(self, a)
            out[a] = _hermite(self.t, y, getattr(self, b), tq) if b else _linear(self.t, y, tq)
        out["yaw"] = _hermite(self.t, self.yaw, self.yaw_dot, tq)
        out["yaw_dot"] = _hermite(self.t, self.yaw_dot, self.yaw_ddot, tq)
        out["yaw_ddot"] = _linear(self.t, self.yaw_ddot, tq)
        return FlatReference(**out)

    def shifted(self, dt: float) -> "FlatReference":
        """The same reference with times t + dt."""
        return FlatReference(**{f.name: getattr(self, f.name) for f in fields(self)} | {"t": self.t + dt})

    @staticmethod
    def from_callables(t: np.ndarray, position: Callable[[np.ndarray, int], np.ndarray],
                       yaw: Callable[[np.ndarray, int], np.ndarray] | None = None) -> "FlatReference":
        """Sample ``position(t, k)`` -> (N, 3) k-th derivative (k = 0..4) and ``yaw(t, k)`` -> (N,)
        (k = 0..2; zero heading if None) at times ``t`` (N,)."""
        t = np.asarray(t, dtype=float)
        p = [np.asarray(position(t, k), dtype=float) for k in range(5)]
        y = [np.asarray(yaw(t, k), dtype=float) if yaw else np.zeros_like(t) for k in range(3)]
        return FlatReference(t, *p, *y)

    @staticmethod
    def concatenate(segments: Sequence["FlatReference"]) -> "FlatReference":
        """Lay segments end to end: each is shifted to start where the previous one ended; a
        segment's first sample is dropped when it falls on the previous segment's last time."""
        if not segments:
            raise ValueError("concatenate needs at least one segment")
        parts, end = [], None
        for seg in segments:
            if end is not None:
                seg = seg.shifted(end - seg.t[0])
                seg_d = {f.name: getattr(seg, f.name)[1:] for f in fields(seg)}
            else:
                seg_d = {f.name: getattr(seg, f.name) for f in fields(seg)}
            parts.append(seg_d)
            end = seg.t[-1]
        return FlatReference(**{f.name: np.concatenate([p[f.name] for p in parts]) for f in fields(FlatReference)})


# --- standard references ------------------------------------------------------------------------
def _grid(T: float, dt: float) -> np.ndarray:
    if not (T > 0 and dt > 0):
        raise ValueError(f"duration and dt must be > 0, got T={T}, dt={dt}")
    n = max(1, int(np.ceil(T / dt - 1e-9)))
    return np.linspace(0.0, T, n + 1)


def _sin_jet(t: np.ndarray, amp: float, w: float, phase: float, k: int) -> np.ndarray:
    """k-th derivative of amp sin(w t + phase)."""
    return amp * w**k * np.sin(w * t + phase + k * np.pi / 2)


def hover(position=(0.0, 0.0, 1.0), T: float = 5.0, dt: float = 0.01, yaw: float = 0.0) -> FlatReference:
    """Hold ``position`` [m] with heading ``yaw`` [rad] for ``T`` [s]."""
    p = np.asarray(position, dtype=float)
    t = _grid(T, dt)
    return FlatReference.from_callables(
        t, lambda t, k: np.broadcast_to(p if k == 0 else np.zeros(3), (len(t), 3)),
        lambda t, k: np.full_like(t, yaw if k == 0 else 0.0))


def step(start=(0.0, 0.0, 1.0), delta=(0.5, 0.0, 0.0), t_step: float = 0.5, T: float = 4.0,
         dt: float = 0.002) -> FlatReference:
    """A position set-point that jumps by ``delta`` [m] at ``t_step`` [s] (derivatives zero)."""
    p0, dp = np.asarray(start, dtype=float), np.asarray(delta, dtype=float)
    t = _grid(T, dt)
    x = np.where((t >= t_step)[:, None], p0 + dp, p0)
    z = np.zeros_like(x)
    return FlatReference(t, x, z, z, z, z, np.zeros_like(t), np.zeros_like(t))


def min_jerk(start, end, T: float, dt: float = 0.01, yaw: float = 0.0) -> FlatReference:
    """Rest-to-rest quintic from ``start`` to ``end`` [m] in ``T`` [s]: x = p0 + (p1 − p0) s(t/T),
    s(τ) = 10 τ³ − 15 τ⁴ + 6 τ⁵ (zero velocity and acceleration at both ends)."""
    p0, dp = np.asarray(start, dtype=float), np.asarray(end, dtype=float) - np.asarray(start, dtype=float)
    c = np.array([0.0, 0.0, 0.0, 10.0, -15.0, 6.0])

    def pos(t, k):
        tau = t / T
        ck = np.polynomial.polynomial.polyder(c, k) if k else c
        return (p0 if k == 0 else 0.0) + np.polynomial.polynomial.polyval(tau, ck)[:, None] * dp / T**k

    return FlatReference.from_callables(_grid(T, dt), pos, lambda t, k: np.full_like(t, yaw if k == 0 else 0.0))


def figure_eight(center=(0.0, 0.0, 1.0), size=(1.0, 0.5), period: float = 6.0, yaw_amplitude: float = np.pi / 4,
                 T: float | None = None, dt: float = 0.01) -> FlatReference:
    """A figure-eight x = a sin(w t), y = b sin(2 w t) about ``center`` with heading
    ψ = yaw_amplitude sin(w t), w = 2π/period; lasts one period unless ``T`` is given."""
    c, (a, b) = np.asarray(center, dtype=float), size
    w = 2 * np.pi / period

    def pos(t, k):
        z = np.zeros_like(t)
        return np.stack((_sin_jet(t, a, w, 0.0, k), _sin_jet(t, b, 2 * w, 0.0, k), z), -1) + (c if k == 0 else 0.0)

    return FlatReference.from_callables(_grid(period if T is None else T, dt), pos,
                                        lambda t, k: _sin_jet(t, yaw_amplitude, w, 0.0, k))


def circle(center=(0.0, 0.0, 1.0), radius: float = 1.0, period: float = 2.0, laps: float = 2.0,
           face_velocity: bool = True, dt: float = 0.005) -> FlatReference:
    """A horizontal circle of ``radius`` [m] flown in ``period`` [s] per lap; the heading follows
    the velocity if ``face_velocity`` (constant yaw rate 2π/period), else stays 0."""
    c = np.asarray(center, dtype=float)
    w = 2 * np.pi / period

    def pos(t, k):
        z = np.zeros_like(t)
        xy = np.stack((_sin_jet(t, radius, w, np.pi / 2, k), _sin_jet(t, radius, w, 0.0, k), z), -1)
        return xy + (c if k == 0 else 0.0)

    def yaw(t, k):
        if not face_velocity:
            return np.zeros_like(t)
        return [w * t + np.pi / 2, np.full_like(t, w), np.zeros_like(t)][k]

    return FlatReference.from_callables(_grid(laps * period, dt), pos, yaw)
