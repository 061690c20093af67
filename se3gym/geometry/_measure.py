"""Measure the series switch points of ``_series.SWITCH`` and the log near-pi switch (dev tool).

Run ``python -m se3gym.geometry._measure``. For every coefficient and dtype it evaluates the
library's own branches (``_series.evaluate`` with a trial ``(t_s, n_terms)``) in that dtype on a
dense log grid of ``t``, with autograd for ``df/dt``, against 80-digit mpmath references, and
reports the pair that minimises the worst relative error of value and derivative together.
Needs mpmath (a dependency of sympy, which torch installs); the library never imports this file.
"""
from __future__ import annotations

import math

import mpmath as mp
import torch

from se3gym.geometry import _series, so3

mp.mp.dps = 80

_REF = {
    "sinc": lambda x: mp.sin(x) / x,
    "cosc": lambda x: (1 - mp.cos(x)) / x**2,
    "sinc3": lambda x: (x - mp.sin(x)) / x**3,
    "cosc4": lambda x: (x**2 + 2 * mp.cos(x) - 2) / (2 * x**4),
    "q3": lambda x: (2 * x - 3 * mp.sin(x) + x * mp.cos(x)) / (2 * x**5),
    "jinv": lambda x: 1 / x**2 - mp.cot(x / 2) / (2 * x),
    "log_scale": lambda x: mp.asin(x) / x,  # argument is sin(theta), t = sin^2
}
# largest t of interest: theta <= pi for the exp/log coefficients, sin^2 <= 1/2 for log_scale
_T_MAX = {"log_scale": 0.5}


def reference(kind: str, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(value, df/dt) at the exact float values of ``t``, in float64."""
    f = _REF[kind]
    vals, ders = [], []
    for ti in t.tolist():
        tm = mp.mpf(ti)
        g = lambda u: f(mp.sqrt(u))  # noqa: E731
        vals.append(float(g(tm)))
        ders.append(float(mp.diff(g, tm)))
    return torch.tensor(vals, dtype=torch.float64), torch.tensor(ders, dtype=torch.float64)


def grid(kind: str, dtype: torch.dtype, n: int = 600) -> torch.Tensor:
    lo = -14.0 if dtype == torch.float64 else -9.0
    hi = math.log10(_T_MAX.get(kind, math.pi**2))
    return torch.logspace(lo, hi, n, dtype=torch.float64).to(dtype)


def errors(kind: str, t: torch.Tensor, switch, ref) -> tuple[float, float]:
    """Worst relative error of value and of df/dt of the library branches with ``switch``."""
    tt = t.clone().requires_grad_(True)
    y = _series.evaluate(kind, tt, switch) if kind != "log_scale" else _log_scale(tt, switch)
    (dy,) = torch.autograd.grad(y.sum(), tt)
    v, d = ref
    # relative error, measured against |f(0)| where f passes through zero (sinc at pi)
    ev = ((y.detach().double() - v).abs() / torch.clamp(v.abs(), min=v[0].abs().item())).max().item()
    ed = ((dy.double() - d).abs() / torch.clamp(d.abs(), min=d[0].abs().item())).max().item()
    return ev, ed


def _log_scale(u: torch.Tensor, switch) -> torch.Tensor:
    """The branch structure used by ``so3._log`` for theta/sin(theta), as a function of sin^2."""
    t_s, n = switch
    small = u < t_s
    r = torch.sqrt(torch.where(small, torch.ones_like(u), u))
    c = torch.sqrt(1.0 - torch.where(small, torch.full_like(u, 0.25), u))
    return torch.where(small, _series.series("log_scale", u, n), torch.atan2(r, c) / r)


def best_switch(kind: str, dtype: torch.dtype):
    """Fewest series terms whose best switch point is within 2x of the best score of all pairs.

    The score of a pair is the worst of the value and derivative errors over the grid."""
    t = grid(kind, dtype)
    ref = reference(kind, t)
    per_n = {}
    for n in range(1, len(_series.TAYLOR[kind]) + 1):
        for t_s in torch.logspace(-8, 0.5, 69, dtype=torch.float64).tolist():
            t_s = float(f"{t_s:.2g}")
            ev, ed = errors(kind, t, (t_s, n), ref)
            cand = (max(ev, ed), t_s, n, ev, ed)
            if n not in per_n or cand[0] < per_n[n][0]:
                per_n[n] = cand
    best = min(c[0] for c in per_n.values())
    return next(per_n[n] for n in sorted(per_n) if per_n[n][0] <= 2.0 * best)


def log_pi_crossover(dtype: torch.dtype, n: int = 400, seed: int = 0):
    """Worst |log(R) - w| per angle for the antisymmetric and the symmetric-part axis formulas."""
    gen = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    rows = []
    for theta in [1.5, 1.8, 2.0, 2.1, 2.2, 2.3, 2.4, 2.5, 2.6, 2.8, 3.0, 3.1, math.pi - 1e-4,
                  math.pi - 1e-7]:
        w = (theta * axis).to(dtype)
        R = so3._exp(w.double()).to(dtype)  # float64 rotation, rounded
        out = {}
        for name, sw in (("antisym", -2.0), ("sym", 2.0)):
            old = so3.LOG_PI_SWITCH[dtype]
            so3.LOG_PI_SWITCH[dtype] = sw
            try:
                lw, wd = so3._log(R).double(), w.double()
                other = wd - 2 * math.pi * wd / wd.norm(dim=-1, keepdim=True)  # same rotation
                err = torch.minimum((lw - wd).norm(dim=-1), (lw - other).norm(dim=-1))
                out[name] = err.max().item()
            finally:
                so3.LOG_PI_SWITCH[dtype] = old
        rows.append((theta, math.cos(theta), out["antisym"], out["sym"]))
    return rows


def main() -> None:
    for dtype in (torch.float32, torch.float64):
        print(f"== {dtype}")
        for kind in _series.TAYLOR:
            score, t_s, n, ev, ed = best_switch(kind, dtype)
            cur = _series.SWITCH[kind][dtype]
            cv, cd = errors(kind, grid(kind, dtype), cur, reference(kind, grid(kind, dtype)))
            print(f"{kind:10s} best t_s={t_s:<8g} n={n:<2d} value {ev:.2e} d/dt {ed:.2e} | "
                  f"table {cur} value {cv:.2e} d/dt {cd:.2e}")
        print("theta  cos  err_antisym  err_sym")
        for theta, c, ea, es in log_pi_crossover(dtype):
            print(f"{theta:.7f} {c:+.3f} {ea:.2e} {es:.2e}")


if __name__ == "__main__":
    main()
