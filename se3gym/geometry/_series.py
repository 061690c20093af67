"""Scalar coefficient functions of the SO(3)/SE(3) exp, log and Jacobians, evaluated stably.

Every coefficient is a function ``f(t)`` of ``t = theta**2`` (``log_scale``: ``t = sin(theta)**2``).
Below a switch point ``t_s`` it is a truncated Taylor series in ``t`` (powers by cumprod, one
matmul for several coefficients); above it, a closed form evaluated at a placeholder ``t`` where
the series is selected, so that both sides of the ``torch.where`` are finite and no NaN leaks
into gradients. Branching on ``t`` (not ``theta``) keeps ``d theta / d w = w / theta`` out of the
small-angle path, so gradients are finite at zero.

``SWITCH`` holds, per coefficient and dtype, ``(t_s, n_terms)``, chosen by measurement:
``python -m se3gym.geometry._measure`` evaluates both branches in the target dtype against
80-digit mpmath references for the value and ``df/dt`` on a dense grid of ``t`` and picks the
pair with the fewest terms whose worst error is within 2x of the best of all pairs.
``tests/geometry/test_series.py`` re-checks the resulting accuracy.
"""
from __future__ import annotations

from fractions import Fraction
from math import factorial

import torch
from torch import Tensor


def _taylor(kind: str, n: int = 10) -> tuple[float, ...]:
    """Taylor coefficients in ``t`` of the coefficient ``kind`` (exact rationals, then float)."""
    if kind == "sinc":  # sin(x)/x
        c = [Fraction((-1) ** k, factorial(2 * k + 1)) for k in range(n)]
    elif kind == "cosc":  # (1 - cos x)/x^2
        c = [Fraction((-1) ** k, factorial(2 * k + 2)) for k in range(n)]
    elif kind == "sinc3":  # (x - sin x)/x^3
        c = [Fraction((-1) ** k, factorial(2 * k + 3)) for k in range(n)]
    elif kind == "cosc4":  # (x^2 + 2 cos x - 2)/(2 x^4)
        c = [Fraction((-1) ** k, factorial(2 * k + 4)) for k in range(n)]
    elif kind == "q3":  # (2x - 3 sin x + x cos x)/(2 x^5); coefficient of x^(2j+1) is (-1)^j (j-1)/(2j+1)!
        c = [Fraction((-1) ** (k + 2) * (k + 1), factorial(2 * k + 5)) for k in range(n)]
    elif kind == "jinv":  # 1/x^2 - cot(x/2)/(2x) = sum_n |B_2n| x^(2n-2)/(2n)!
        bern = [Fraction(1, 6), Fraction(1, 30), Fraction(1, 42), Fraction(1, 30), Fraction(5, 66),
                Fraction(691, 2730), Fraction(7, 6), Fraction(3617, 510), Fraction(43867, 798),
                Fraction(174611, 330)]
        c = [bern[k] / factorial(2 * k + 2) for k in range(n)]
    elif kind == "log_scale":  # asin(s)/s in u = s^2
        c = [Fraction(factorial(2 * k), 4**k * factorial(k) ** 2 * (2 * k + 1)) for k in range(n)]
    else:
        raise KeyError(kind)
    return tuple(float(x) for x in c)


def _closed(kind: str, t: Tensor) -> Tensor:
    """Closed form of ``kind`` at ``t > 0`` (callers pass a placeholder where t is tiny)."""
    x = torch.sqrt(t)
    if kind == "sinc":
        return torch.sin(x) / x
    if kind == "cosc":
        # 2 sin^2(x/2)/x^2: no 1 - cos cancellation
        h = torch.sin(0.5 * x) / x
        return 2.0 * h * h
    if kind == "sinc3":
        return (x - torch.sin(x)) / (t * x)
    if kind == "cosc4":
        # x^2 - 4 sin^2(x/2) keeps the 1 - cos part exact
        s = torch.sin(0.5 * x)
        return (t - 4.0 * s * s) / (2.0 * t * t)
    if kind == "q3":
        return (2.0 * x - 3.0 * torch.sin(x) + x * torch.cos(x)) / (2.0 * t * t * x)
    if kind == "jinv":
        # 1/x^2 - cos(x/2)/(2 x sin(x/2)); finite on (0, 2 pi)
        h = 0.5 * x
        return 1.0 / t - torch.cos(h) / (2.0 * x * torch.sin(h))
    if kind == "log_scale":
        # atan2 form of asin(s)/s for s in [0, 1]; the log itself uses the true cos(theta)
        return torch.atan2(x, torch.sqrt(torch.clamp(1.0 - t, min=0.0))) / x
    raise KeyError(kind)


TAYLOR = {k: _taylor(k) for k in ("sinc", "cosc", "sinc3", "cosc4", "q3", "jinv", "log_scale")}

# (t_s, n_terms) per coefficient and dtype, from `python -m se3gym.geometry._measure`.
# Series for t < t_s. Rule: the fewest terms whose best t_s is within 2x of the best worst-case
# error of all (t_s, n) pairs; errors on t in [1e-9 (f32) or 1e-14 (f64), pi^2] (sin^2 <= 1/2
# for log_scale), relative to max(|f(t)|, |f(0)|); asserted in tests/geometry/test_series.py.
SWITCH: dict[str, dict[torch.dtype, tuple[float, int]]] = {
    #                 float32 (t_s, n)  worst rel. err value, d/dt | float64 (t_s, n)  value, d/dt
    "sinc": {torch.float32: (0.75, 5), torch.float64: (0.75, 9)},       # 6e-8 2e-7 | 1e-16 5e-16
    "cosc": {torch.float32: (2.4, 6), torch.float64: (0.75, 9)},        # 1e-7 3e-7 | 2e-16 1e-15
    "sinc3": {torch.float32: (1.8, 5), torch.float64: (1.8, 9)},        # 1e-7 1e-6 | 2e-16 2e-15
    "cosc4": {torch.float32: (3.2, 5), torch.float64: (2.4, 9)},        # 2e-7 4e-6 | 5e-16 1e-14
    "q3": {torch.float32: (3.2, 5), torch.float64: (3.2, 10)},          # 5e-7 9e-6 | 7e-16 7e-15
    "jinv": {torch.float32: (3.2, 6), torch.float64: (0.75, 9)},        # 4e-7 2e-5 | 2e-15 2e-13
    "log_scale": {torch.float32: (0.13, 7), torch.float64: (0.0075, 8)},  # 1e-7 3e-6 | 2e-16 4e-14
}


_CACHE: dict = {}


def _table(kinds: tuple[str, ...], switches: tuple[tuple[float, int], ...], like: Tensor):
    """Cached (coefficient matrix (n_max, k), switch points (k,)) for ``kinds`` in ``like``'s dtype."""
    key = (kinds, switches, like.dtype, like.device)
    if key not in _CACHE:
        n_max = max(n for _, n in switches)
        C = torch.zeros(n_max, len(kinds), dtype=like.dtype, device=like.device)
        for j, (kind, (_, n)) in enumerate(zip(kinds, switches)):
            C[:n, j] = torch.tensor(TAYLOR[kind][:n], dtype=like.dtype)
        t_s = torch.tensor([ts for ts, _ in switches], dtype=like.dtype, device=like.device)
        _CACHE[key] = (C, t_s, min(ts for ts, _ in switches))
    return _CACHE[key]


def evaluate_many(kinds: tuple[str, ...], t: Tensor,
                  switches: tuple[tuple[float, int], ...] | None = None) -> Tensor:
    """Several coefficients at once, sharing powers of ``t`` and sin/cos: (...) -> (..., len(kinds)).

    Per coefficient the series is selected below its own switch point; below the smallest switch
    point the closed forms are evaluated at the placeholder ``t = t_min > 0`` (finite values and
    zero gradients on the unselected side). Values equal those of :func:`evaluate`.
    """
    if switches is None:
        switches = tuple(SWITCH[k][t.dtype] for k in kinds)
    C, t_s, t_min = _table(kinds, switches, t)
    n_max = C.shape[0]
    powers = torch.cumprod(t.unsqueeze(-1).expand(t.shape + (n_max - 1,)), -1)
    series = C[0] + powers @ C[1:]
    # placeholder t_min > 0 (clamp: zero gradient below) keeps the closed forms finite where unused
    t_big = torch.clamp(t, min=t_min)
    closed = torch.stack([_closed(k, t_big) for k in kinds], -1) if len(kinds) > 1 else _closed(kinds[0], t_big)[..., None]
    return torch.where(t.unsqueeze(-1) < t_s, series, closed)


_wrapped = getattr(getattr(torch._C, "_functorch", None), "is_functorch_wrapped_tensor", None)
_fwad = torch.autograd.forward_ad


def _plain(t: Tensor) -> bool:
    """``t`` is an ordinary tensor outside autograd and functorch transforms (vmap, jacrev) and
    carries no forward-mode tangent (``torch.autograd.forward_ad`` duals, which
    ``torch.autograd.functional.jacobian(strategy="forward-mode")`` makes): a compiled kernel would
    drop it silently."""
    if torch.is_grad_enabled() and t.requires_grad:
        return False
    if getattr(_fwad, "_current_level", 0) >= 0 and _fwad.unpack_dual(t).tangent is not None:  # (private: if gone, ask)
        return False
    return _wrapped is not None and not _wrapped(t)


def horner(kind: str, t: Tensor) -> Tensor:
    """Coefficient ``kind`` at ``t >= 0`` (...) -> (...), one plane at a time: the series by Horner's
    rule below ``SWITCH``'s point, the closed form above (at the switch point where the series is
    selected: finite values, zero gradients). Equal to :func:`evaluate` to rounding; no stacking,
    so it suits hot loops over contiguous component planes (:func:`se3gym.geometry.se3._exp`)."""
    t_s, n = SWITCH[kind][t.dtype]
    plain = _plain(t)  # no autograd or functorch transform sees t: in place, and a data-dependent branch
    t_max = (float(t.max()) if t.numel() else 0.0) if plain else None
    small = plain and t_max < t_s  # all on the series side (the integrators' small steps)
    c = TAYLOR[kind][:_terms(kind, t.dtype, t_max) if small else n]
    s = torch.full_like(t, c[-1])
    for a in reversed(c[:-1]):
        s = s.mul_(t).add_(a) if plain else s * t + a
    if small:
        return s
    return torch.where(t < t_s, s, _closed(kind, torch.clamp(t, min=t_s)))


def _terms(kind: str, dtype: torch.dtype, t_max: float) -> int:
    """Series terms :func:`horner` needs for ``t <= t_max`` below the switch point: the fewest whose
    first omitted term is below a quarter ulp of ``f(0)`` (the series alternate with falling terms,
    so the tail is smaller still), at most ``SWITCH``'s count. Small steps need a few terms only."""
    c = TAYLOR[kind]
    n = SWITCH[kind][dtype][1]
    bound = 0.25 * torch.finfo(dtype).eps * abs(c[0])
    for k in range(1, n):
        if abs(c[k]) * t_max**k <= bound:
            return k
    return n


def series(kind: str, t: Tensor, n: int | None = None) -> Tensor:
    """Truncated Taylor series of ``kind`` alone (``n`` terms, default from ``SWITCH``), (...) -> (...)."""
    n = SWITCH[kind][t.dtype][1] if n is None else n
    C, _, _ = _table((kind,), ((0.0, n),), t)
    powers = torch.cumprod(t.unsqueeze(-1).expand(t.shape + (n - 1,)), -1)
    return C[0, 0] + (powers @ C[1:])[..., 0]


def evaluate(kind: str, t: Tensor, switch: tuple[float, int] | None = None) -> Tensor:
    """Coefficient ``kind`` at ``t >= 0`` (shape ``(...)``), series below the switch point.

    Args:
        kind: one of the keys of ``SWITCH``.
        t: (...) squared angle (``sin^2`` for ``log_scale``).
        switch: override ``(t_s, n_terms)`` (used by the measurement script).
    """
    return evaluate_many((kind,), t, None if switch is None else (switch,))[..., 0]
