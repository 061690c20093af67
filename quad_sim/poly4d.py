"""A path to real flight: the Crazyflie high-level commander's piecewise polynomials.

The firmware flies a trajectory as pieces of 7th-degree polynomials in x, y, z and yaw (its
``poly4d``: a duration and 8 coefficients per axis, ascending powers of the time since the piece
started, in seconds). crazyswarm's ``uav_trajectory`` reads them from a CSV with the header
:data:`CSV_HEADER`, one piece a row (``Duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7``).

:func:`fit` fits such pieces to sampled flat outputs (a :class:`~quad_sim.FlatReference` or a flown
log): least squares on position, velocity and acceleration samples, with the pieces joined
continuously through the 4th derivative (snap, so the feed-forward body rates and moments are
continuous where pieces meet) and the course's start and end matched exactly in position,
velocity and acceleration. Each piece is solved in its normalised time ``u = tau / duration`` and
its coefficients converted to seconds at the end, so short pieces stay well conditioned.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CSV_HEADER", "DEGREE", "Poly4D", "fit", "piece_breaks"]

DEGREE = 7
SIZE = DEGREE + 1
AXES = ("x", "y", "z", "yaw")
CSV_HEADER = "Duration," + ",".join(f"{a}^{i}" for a in AXES for i in range(SIZE))
CONTINUITY = 4  # derivatives 0..4 (position through snap) agree where pieces meet


def _falling(k: int) -> np.ndarray:
    """(SIZE,) factors i (i-1) ... (i-k+1) of the k-th derivative of u^i (0 where i < k)."""
    return np.array([math.perm(i, k) if i >= k else 0 for i in range(SIZE)], dtype=float)


def _basis(u: np.ndarray, k: int) -> np.ndarray:
    """(N, SIZE) rows ``d^k/du^k u^i`` at ``u`` (N,)."""
    pw = np.maximum(np.arange(SIZE) - k, 0)
    return _falling(k) * np.power.outer(np.asarray(u, dtype=float), pw)


@dataclass(frozen=True)
class Poly4D:
    """Piecewise 7th-degree polynomials in x, y, z, yaw (the Crazyflie's ``poly4d`` pieces).

    Attributes:
        durations: (P,) piece durations [s].
        coeffs: (P, 4, 8) coefficients per piece and axis (x, y, z [m], yaw [rad]) of ascending
            powers of the time since the piece started [s].
    """

    durations: np.ndarray
    coeffs: np.ndarray

    def __post_init__(self) -> None:
        d = np.asarray(self.durations, dtype=float).reshape(-1)
        c = np.asarray(self.coeffs, dtype=float)
        if c.shape != (d.shape[0], 4, SIZE) or d.shape[0] < 1:
            raise ValueError(f"Poly4D needs durations (P,) and coeffs (P, 4, {SIZE}) with P >= 1, "
                             f"got {d.shape} and {c.shape}")
        if not (np.all(np.isfinite(d)) and np.all(d > 0) and np.all(np.isfinite(c))):
            raise ValueError("Poly4D durations must be finite and > 0, coefficients finite")
        object.__setattr__(self, "durations", d)
        object.__setattr__(self, "coeffs", c)

    @property
    def n_pieces(self) -> int:
        return int(self.durations.shape[0])

    @property
    def duration(self) -> float:
        return float(self.durations.sum())

    @property
    def breaks(self) -> np.ndarray:
        """(P + 1,) piece start times and the end [s], from 0."""
        return np.concatenate(([0.0], np.cumsum(self.durations)))

    def evaluate(self, t, k: int = 0) -> np.ndarray:
        """(N, 4) k-th time derivative of (x, y, z, yaw) at times ``t`` (N,) [s] (clamped to the
        trajectory's span)."""
        t = np.clip(np.asarray(t, dtype=float).reshape(-1), 0.0, self.duration)
        j = np.clip(np.searchsorted(self.breaks, t, side="right") - 1, 0, self.n_pieces - 1)
        tau = t - self.breaks[j]
        rows = _basis(tau, k)  # (N, SIZE) in seconds
        return np.einsum("ni,nai->na", rows, self.coeffs[j])

    def reference(self, dt: float = 0.01):
        """The pieces as a :class:`~quad_sim.FlatReference` sampled every ``dt`` [s] (derivatives
        of position through snap and of yaw through its second, all analytic)."""
        from quad_sim.reference import FlatReference

        n = max(int(math.ceil(self.duration / dt - 1e-9)), 1)
        t = np.linspace(0.0, self.duration, n + 1)
        return FlatReference.from_callables(t, lambda tt, k: self.evaluate(tt, k)[:, :3],
                                            lambda tt, k: self.evaluate(tt, k)[:, 3])

    def max_joint_jump(self, k: int) -> float:
        """Largest jump of the k-th derivative (any axis) where consecutive pieces meet."""
        if self.n_pieces < 2:
            return 0.0
        ends = np.einsum("pi,pai->pa", np.stack([_basis([d], k)[0] for d in self.durations[:-1]]),
                         self.coeffs[:-1])
        starts = self.coeffs[1:, :, k] * math.factorial(k)
        return float(np.abs(ends - starts).max())

    # --- files ---------------------------------------------------------------------------------
    def to_csv(self, path: str | Path) -> Path:
        """Write crazyswarm's ``uav_trajectory`` CSV (atomically); returns the path."""
        from se3gym._io import atomic_write_text

        rows = np.concatenate((self.durations[:, None], self.coeffs.reshape(self.n_pieces, -1)), 1)
        text = CSV_HEADER + "\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n"
        return atomic_write_text(path, text)

    @staticmethod
    def from_csv(path: str | Path) -> "Poly4D":
        """Read a ``uav_trajectory`` CSV (header line, then 33 numbers a row)."""
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"trajectory CSV not found: {p}")
        try:
            data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{p}: not a poly4d CSV ({exc})") from None
        if data.shape[1] != 1 + 4 * SIZE:
            raise ValueError(f"{p}: expected {1 + 4 * SIZE} columns a row (duration + 4 x 8 coefficients), "
                             f"got {data.shape[1]}")
        return Poly4D(data[:, 0], data[:, 1:].reshape(-1, 4, SIZE))


def piece_breaks(segment_durations, max_piece: float = 0.5) -> np.ndarray:
    """(P + 1,) break times [s]: every segment split into equal pieces of at most ``max_piece``."""
    d = np.asarray(segment_durations, dtype=float).reshape(-1)
    if d.size < 1 or not np.all(np.isfinite(d) & (d > 0)):
        raise ValueError(f"segment durations must be finite and > 0, got {d.tolist()}")
    if not (math.isfinite(max_piece) and max_piece > 0):
        raise ValueError(f"max_piece must be a duration > 0 [s], got {max_piece}")
    out = [0.0]
    for T in d:
        n = max(int(math.ceil(T / max_piece - 1e-9)), 1)
        out += list(out[-1] + T * np.arange(1, n + 1) / n)
    return np.array(out)


def fit(t, values: np.ndarray, breaks, *, velocity: np.ndarray | None = None,
        acceleration: np.ndarray | None = None) -> Poly4D:
    """Fit :class:`Poly4D` pieces to samples of (x, y, z, yaw).

    Args:
        t: (N,) sample times [s], from ``breaks[0]`` to ``breaks[-1]``.
        values: (N, 4) x, y, z [m] and yaw [rad] (unwrapped: continuous).
        breaks: (P + 1,) piece break times [s] (e.g. :func:`piece_breaks`).
        velocity, acceleration: optional (N, 4) first and second time derivatives, fitted too
            (weighted by the typical piece duration so every row has length units).

    Returns:
        The pieces (times from ``breaks[0]``): continuous through the 4th derivative at every
        break, exact in value, velocity and acceleration (where given) at both ends.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    b = np.asarray(breaks, dtype=float).reshape(-1)
    Y = np.asarray(values, dtype=float)
    if Y.shape != (t.shape[0], 4) or b.size < 2 or not np.all(np.diff(b) > 0):
        raise ValueError(f"fit needs t (N,), values (N, 4) and increasing breaks (P + 1,), got {t.shape}, "
                         f"{Y.shape}, {b.shape}")
    if not (np.all(np.isfinite(Y)) and np.all(np.isfinite(t))):
        raise ValueError("fit: samples contain NaN or Inf")
    P, D = b.size - 1, np.diff(b)
    h = float(np.median(D))
    data = [(0, Y, 1.0)] + [(k, v, h**k) for k, v in ((1, velocity), (2, acceleration)) if v is not None]
    j = np.clip(np.searchsorted(b, t, side="right") - 1, 0, P - 1)
    u = (t - b[j]) / D[j]
    n_var = P * SIZE
    rows, rhs = [], []
    for k, V, w in data:  # d^k/dt^k = D^-k d^k/du^k, weighted by h^k
        A = np.zeros((t.size, n_var))
        block = _basis(u, k) * (w / D[j] ** k)[:, None]
        for i in range(SIZE):
            A[np.arange(t.size), j * SIZE + i] = block[:, i]
        rows.append(A)
        rhs.append(w * np.asarray(V, dtype=float))
    A, B = np.vstack(rows), np.vstack(rhs)
    # constraints: continuity at the interior breaks, value/velocity/acceleration at the ends
    C, d = [], []
    for p in range(P - 1):
        for k in range(CONTINUITY + 1):
            row = np.zeros(n_var)
            row[p * SIZE:(p + 1) * SIZE] = _basis([1.0], k)[0] * (h / D[p]) ** k
            row[(p + 1) * SIZE:(p + 2) * SIZE] = -_basis([0.0], k)[0] * (h / D[p + 1]) ** k
            C.append(row)
            d.append(np.zeros(4))
    for k, V, w in data:
        for piece, uu, idx in ((0, 0.0, 0), (P - 1, 1.0, -1)):
            row = np.zeros(n_var)
            row[piece * SIZE:(piece + 1) * SIZE] = _basis([uu], k)[0] * (h / D[piece]) ** k
            C.append(row)
            d.append(h**k * np.asarray(V, dtype=float)[idx])
    C, dd = np.array(C), np.array(d)
    # equality-constrained least squares through the KKT system
    K = np.block([[A.T @ A, C.T], [C, np.zeros((len(C), len(C)))]])
    R = np.vstack([A.T @ B, dd])
    sol = np.linalg.lstsq(K, R, rcond=None)[0][:n_var]  # (n_var, 4) normalised-time coefficients
    a = sol.reshape(P, SIZE, 4).transpose(0, 2, 1)  # (P, 4, SIZE)
    coeffs = a / D[:, None, None] ** np.arange(SIZE)  # u^i = (tau / D)^i
    return Poly4D(D, coeffs)
