"""Twist polynomials ``xi(t) = sum_j c_j t^j`` on [0, T], stored in normalised time.

Internally the polynomial is ``xi(t) = sum_j a_j tau^j`` with ``tau = t / T`` and ``a_j = c_j T^j``
(docs/design.md, "Trajectory model"): raw-time monomials reach ``|c_j T^j| ~ 1e6`` at T = 3 s and
degree 12 and lose the boundary data; normalised coefficients stay the size of the twist.
Every ``a_j`` has the units of a twist (rad/s, m/s).
"""
from __future__ import annotations

import math
import weakref

import torch
from torch import Tensor

from se3gym._checks import broadcast_shapes, check_positive, check_tensor
from se3gym.geometry.metrics import check_metric
from se3gym.trajectory import integrate, jets

MAX_DEGREE = 12

# Prepared metrics (Christoffel and curvature tables) of recently used constant W tensors of at
# most _CACHE_MAX_BATCH matrices: (weak reference, version counter, batch shape, jets.Metric).
# The weak reference and the version counter rule out hits on freed, recycled or modified tensors.
_METRIC_CACHE: list = []
_CACHE_SIZE = 8
_CACHE_MAX_BATCH = 4096


def _as_T(T: Tensor | float, like: Tensor) -> Tensor:
    if isinstance(T, Tensor):
        check_tensor(T, "T")
        if T.dtype != like.dtype:
            raise ValueError(f"T must have the dtype of the coefficients ({like.dtype}), got {T.dtype}")
    else:
        T = torch.as_tensor(float(T), dtype=like.dtype, device=like.device)
        check_tensor(T, "T")
    check_positive(T, "T")
    return T


class TwistPolynomial:
    """A batch of twist polynomials of degree ``n <= 12`` with durations ``T``.

    Args:
        coeffs: (..., 6, n+1) raw-time coefficients, ``coeffs[..., i, j]`` multiplies ``t**j``
            (t in s), so column j has units of twist / s^j.
        T: duration [s], > 0: a number or a tensor broadcastable to the batch shape ``...``.

    Use :meth:`from_normalized` to build from normalised coefficients ``a_j = c_j T^j`` (the
    preferred, well-conditioned form; :func:`se3gym.trajectory.complete` returns this).
    """

    __slots__ = ("_a", "_T")

    def __init__(self, coeffs: Tensor, T: Tensor | float) -> None:
        a, T = self._validate(coeffs, T, "coeffs")
        j = torch.arange(a.shape[-1], dtype=a.dtype, device=a.device)
        self._set(a * T[..., None, None] ** j, T)

    @classmethod
    def from_normalized(cls, a: Tensor, T: Tensor | float) -> "TwistPolynomial":
        """Build from normalised coefficients ``a`` (..., 6, n+1): ``xi(t) = sum_j a_j (t/T)^j``."""
        a, T = cls._validate(a, T, "a")
        obj = cls.__new__(cls)
        obj._set(a, T)
        return obj

    @classmethod
    def _trusted(cls, a: Tensor, T: Tensor) -> "TwistPolynomial":
        """:meth:`from_normalized` for coefficients the library built itself: ``a`` (..., 6, n+1)
        and ``T`` (...) of the same batch shape and dtype, without the checks (they cost more than a
        small plan; a non-finite plan is reported by the caller, e.g. ``PlanInfo.finite``)."""
        obj = cls.__new__(cls)
        obj._set(a, T)
        return obj

    @staticmethod
    def _validate(a: Tensor, T: Tensor | float, name: str) -> tuple[Tensor, Tensor]:
        check_tensor(a, name)
        if a.dim() < 2 or a.shape[-2] != 6:
            raise ValueError(f"{name} must have shape (..., 6, n+1), got {tuple(a.shape)}")
        n = a.shape[-1] - 1
        if n < 0 or n > MAX_DEGREE:
            raise ValueError(f"degree must be in 0..{MAX_DEGREE}, got {n} ({name} shape {tuple(a.shape)})")
        T = _as_T(T, a)
        try:
            shape = broadcast_shapes(a.shape[:-2], T.shape)
        except RuntimeError:
            raise ValueError(f"T of shape {tuple(T.shape)} does not broadcast to the batch shape "
                             f"{tuple(a.shape[:-2])}") from None
        return a.expand(shape + a.shape[-2:]), T.expand(shape)

    def _set(self, a: Tensor, T: Tensor) -> None:
        self._a, self._T = a, T

    # ------------------------------------------------------------------ batching conveniences

    @property
    def normalized(self) -> Tensor:
        """(..., 6, n+1) normalised coefficients ``a_j = c_j T^j``."""
        return self._a

    @property
    def coeffs(self) -> Tensor:
        """(..., 6, n+1) raw-time coefficients ``c_j = a_j / T^j``."""
        j = torch.arange(self.degree + 1, dtype=self.dtype, device=self.device)
        return self._a / self._T[..., None, None] ** j

    @property
    def T(self) -> Tensor:
        """(...) durations [s]."""
        return self._T

    @property
    def shape(self) -> torch.Size:
        """Batch shape ``...``."""
        return self._a.shape[:-2]

    @property
    def degree(self) -> int:
        return self._a.shape[-1] - 1

    @property
    def dtype(self) -> torch.dtype:
        return self._a.dtype

    @property
    def device(self) -> torch.device:
        return self._a.device

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError("len() of an unbatched TwistPolynomial")
        return self.shape[0]

    def __getitem__(self, idx) -> "TwistPolynomial":
        """Index the batch dims, e.g. ``poly[3]``, ``poly[:8]``, ``poly[mask]``."""
        if not isinstance(idx, tuple):
            idx = (idx,)
        a = self._a[idx + (Ellipsis, slice(None), slice(None))]
        return TwistPolynomial.from_normalized(a, self._T[idx])

    def reshape(self, *shape) -> "TwistPolynomial":
        shape = tuple(shape[0]) if len(shape) == 1 and isinstance(shape[0], (tuple, list)) else shape
        a = self._a.reshape(shape + (6, self.degree + 1))
        return TwistPolynomial.from_normalized(a, self._T.reshape(a.shape[:-2]))

    @staticmethod
    def cat(polys: list["TwistPolynomial"], dim: int = 0) -> "TwistPolynomial":
        """Concatenate polynomials of equal degree along batch dim ``dim`` (>= 0)."""
        a = torch.cat([p._a for p in polys], dim)
        return TwistPolynomial.from_normalized(a, torch.cat([p._T for p in polys], dim))

    def detach(self) -> "TwistPolynomial":
        return TwistPolynomial.from_normalized(self._a.detach(), self._T.detach())

    def to(self, *args, **kwargs) -> "TwistPolynomial":
        """Like ``Tensor.to`` (device and/or float dtype)."""
        return TwistPolynomial.from_normalized(self._a.to(*args, **kwargs), self._T.to(*args, **kwargs))

    def __repr__(self) -> str:
        return (f"TwistPolynomial(shape={tuple(self.shape)}, degree={self.degree}, "
                f"dtype={self.dtype}, T={'...' if self._T.numel() > 4 else self._T.tolist()})")

    # ------------------------------------------------------------------ evaluation

    def _tau(self, t: Tensor | None, tau: Tensor | None) -> Tensor:
        """Normalised points, (..., M) broadcast against the batch, or (M,) shared."""
        if (t is None) == (tau is None):
            raise ValueError("give exactly one of t (seconds) or tau (normalised time t/T)")
        x = t if tau is None else tau
        check_tensor(x, "t" if tau is None else "tau")
        if x.dtype != self.dtype:
            raise ValueError(f"time points must have dtype {self.dtype}, got {x.dtype}")
        if x.dim() == 0:
            raise ValueError("time points must have shape (M,) or (..., M), got a scalar")
        if tau is not None and x.dim() == 1:
            return x
        T = self._T[..., None]
        try:
            torch.broadcast_shapes(x.shape[:-1], self.shape)
        except RuntimeError:
            raise ValueError(f"time points of shape {tuple(x.shape)} do not broadcast to the batch "
                             f"shape {tuple(self.shape)} + (M,)") from None
        return x / T if tau is None else x.expand(torch.broadcast_shapes(x.shape, T.shape))

    def _jet_layout(self, tau: Tensor, K: int, batch: torch.Size) -> Tensor:
        """Taylor jet ``xi^(k)/k!`` (k = 0..K) at ``tau``, component-first (6, K+1, M, B)."""
        n = self.degree
        a = self._a.expand(batch + self._a.shape[-2:]).reshape(-1, 6, n + 1)
        T = self._T.expand(batch).reshape(-1)
        Bf, M = a.shape[0], tau.shape[-1]
        coef = torch.as_tensor(jets.binomial_table(n, K), dtype=self.dtype, device=self.device)
        k = torch.arange(K + 1)
        j = torch.arange(n + 1)
        idx = (j[None, :] - k[:, None]).clamp_min(0)
        # The GEMMs write the component-first layout directly (or after one plain 2-D transpose):
        # general permuted copies are several times slower here.
        if tau.dim() == 1:  # shared points
            D = (_powers(tau, n)[:, idx] * coef).transpose(0, 1).reshape(1, (K + 1) * M, n + 1)
            X = torch.matmul(D, a.permute(1, 2, 0)).reshape(6, K + 1, M, Bf)
        else:
            tau = tau.expand(batch + tau.shape[-1:]).reshape(Bf, M)
            D = _powers(tau, n)[:, :, idx] * coef  # (B, M, K+1, n+1)
            X = torch.bmm(D.reshape(Bf, M * (K + 1), n + 1), a.transpose(1, 2))  # (B, M (K+1), 6)
            X = X.reshape(Bf, -1).t().contiguous().reshape(M, K + 1, 6, Bf).permute(2, 1, 0, 3).contiguous()
        Tpow = T[None, :] ** -k.to(self.dtype)[:, None]  # (K+1, B)
        return X * Tpow[None, :, None, :]

    def _batch_with(self, x: Tensor | None, W: Tensor | None) -> torch.Size:
        shapes = [self.shape]
        if x is not None and x.dim() > 1:
            shapes.append(x.shape[:-1])
        if W is not None:
            shapes.append(W.shape[:-2])
        try:
            return torch.broadcast_shapes(*shapes)
        except RuntimeError:
            raise ValueError(f"shapes do not broadcast: batch {tuple(self.shape)}"
                             + (f", points {tuple(x.shape)}" if x is not None else "")
                             + (f", W {tuple(W.shape)}" if W is not None else "")) from None

    def twist(self, t: Tensor | None = None, order: int = 0, *, tau: Tensor | None = None) -> Tensor:
        """Exact ``order``-th time derivative of the twist.

        Args:
            t: (M,) or (..., M) times [s] (broadcast against the batch), or
            tau: the same in normalised time ``t / T`` (keyword).
            order: derivative order k >= 0 (units twist / s^k).

        Returns:
            (..., M, 6).
        """
        if not isinstance(order, int) or order < 0:
            raise ValueError(f"order must be an int >= 0, got {order!r}")
        x = self._tau(t, tau)
        batch = self._batch_with(x, None)
        X = self._jet_layout(x, order, batch)[:, order] * math.factorial(order)
        return X.permute(2, 1, 0).reshape(batch + (x.shape[-1], 6))

    def _metric(self, W: Tensor, batch: torch.Size) -> jets.Metric:
        shared = W.dim() == 2 or W[..., 0, 0].numel() == 1
        key = torch.Size(()) if shared else batch
        cache = not W.requires_grad and W.numel() <= 36 * _CACHE_MAX_BATCH
        if cache:  # the tables of a constant W are reused (solvers loop on one W)
            for ref, version, b, m in _METRIC_CACHE:
                if ref() is W and version == W._version and b == key:
                    return m
        m = jets.Metric(W.reshape(1, 6, 6) if shared else W.expand(batch + (6, 6)).reshape(-1, 6, 6))
        if cache:
            _METRIC_CACHE.insert(0, (weakref.ref(W), W._version, key, m))
            del _METRIC_CACHE[_CACHE_SIZE:]
        return m

    def _prepare(self, W: Tensor, t, tau, k_max: int):
        check_metric(W)
        if W.dtype != self.dtype:
            raise ValueError(f"W must have dtype {self.dtype}, got {W.dtype}")
        x = self._tau(t, tau)
        batch = self._batch_with(x, W)
        return x, batch, self._metric(W, batch)

    def covariant_derivatives(self, W: Tensor, k_max: int, t: Tensor | None = None, *,
                              tau: Tensor | None = None) -> Tensor:
        """``nabla_V^k V`` for k = 0..k_max at the points (body coordinates, units twist / s^k).

        Args:
            W: (..., 6, 6) or (6, 6) SPD metric (broadcast against the batch).
            k_max: 0..5.
            t: (M,) or (..., M) times [s], or ``tau`` normalised times (keyword).

        Returns:
            (..., k_max+1, M, 6); ``[..., k, :, :]`` is ``nabla^k V``.
        """
        if not isinstance(k_max, int) or not 0 <= k_max <= jets.K_MAX:
            raise ValueError(f"k_max must be an int in 0..{jets.K_MAX}, got {k_max!r}")
        x, batch, metric = self._prepare(W, t, tau, k_max)
        Y = jets.chunked(_jets_kernel, self._jet_layout(x, k_max, batch), metric, k_max)  # (B, k+1, M, 6)
        return Y.reshape(batch + Y.shape[1:])

    def el_residual(self, W: Tensor, s: int = 3, t: Tensor | None = None, *,
                    tau: Tensor | None = None) -> Tensor:
        """Euler-Lagrange residual ``E_s`` of ``J_s`` at the points (units twist / s^(2s-1)).

        ``E_s = nabla^{2s-1} V + sum_{j=2..s} (-1)^j R(nabla^{2s-j-1} V, nabla^{j-2} V) V``;
        an optimal curve has ``E_s = 0``.

        Args:
            W: (..., 6, 6) or (6, 6) SPD metric.
            s: order 1, 2 or 3.
            t: (M,) or (..., M) times [s], or ``tau`` normalised times (keyword).

        Returns:
            (..., M, 6).
        """
        _check_s(s)
        x, batch, metric = self._prepare(W, t, tau, 2 * s - 1)
        E = jets.chunked(_el_kernel, self._jet_layout(x, 2 * s - 1, batch), metric, s, curvature=s > 1)
        return E.reshape(batch + E.shape[1:])  # (B, M, 6) -> (..., M, 6)

    def energy(self, W: Tensor, s: int = 3) -> Tensor:
        """``J_s = int_0^T |nabla_V^{s-1} V|_W^2 dt``, exact (Gauss-Legendre, ``s n + 1`` nodes).

        Args:
            W: (..., 6, 6) or (6, 6) SPD metric.
            s: order 1, 2 or 3.

        Returns:
            (...) energies (units of ``W`` times twist^2 / s^(2s-3)).
        """
        _check_s(s)
        nodes, weights = jets.gauss_legendre(s * self.degree + 1, self.dtype, self.device)
        _, batch, metric = self._prepare(W, None, nodes, s - 1)
        q = jets.chunked(_energy_density, self._jet_layout(nodes, s - 1, batch), metric, s)  # (B, Q)
        J = (q * weights).sum(-1) * self._T.expand(batch).reshape(-1)
        return J.reshape(batch)

    # ------------------------------------------------------------------ poses

    def increments(self, n_steps: int, method: str = "magnus4") -> Tensor:
        """(..., n_steps, 6) Lie-algebra increments ``Omega_k`` on the uniform grid, see
        :func:`se3gym.trajectory.integrate.increments`."""
        return integrate.increments(self, n_steps, method)

    def poses(self, n_steps: int, method: str = "magnus4", g0: Tensor | None = None) -> Tensor:
        """Poses ``g(t_k)``, ``t_k = k T / n_steps``, k = 0..n_steps, from ``g0`` (default I).

        Returns:
            (..., n_steps+1, 4, 4).
        """
        return integrate.poses(self, n_steps, method, g0)

    def end_pose(self, n_steps: int, method: str = "magnus4", g0: Tensor | None = None) -> Tensor:
        """Pose at ``T``, (..., 4, 4) (same integrator as :meth:`poses`, product as a tree)."""
        return integrate.end_pose(self, n_steps, method, g0)


def _jets_kernel(X: Tensor, metric: jets.Metric, k_max: int) -> Tensor:
    return jets.jets(X, metric, k_max).permute(3, 1, 2, 0)  # (B, k+1, M, 6)


def _el_kernel(X: Tensor, metric: jets.Metric, s: int) -> Tensor:
    return jets.el_from_jets(jets.jets(X, metric, 2 * s - 1), metric, s)  # (B, M, 6)


def _energy_density(X: Tensor, metric: jets.Metric, s: int) -> Tensor:
    Y = jets.jets(X, metric, s - 1)[:, s - 1]
    return metric.inner(Y, Y).T  # (B, Q)


def _powers(tau: Tensor, n: int) -> Tensor:
    """(..., M) -> (..., M, n+1) ``tau^p``, p = 0..n, by a cumulative product (finite gradients at 0)."""
    ones = torch.ones_like(tau).unsqueeze(-1)
    if n == 0:
        return ones
    return torch.cat((ones, torch.cumprod(tau.unsqueeze(-1).expand(tau.shape + (n,)), -1)), -1)


def _check_s(s: object) -> None:
    if s not in (1, 2, 3) or isinstance(s, bool):
        raise ValueError(f"s must be 1, 2 or 3, got {s!r}")
