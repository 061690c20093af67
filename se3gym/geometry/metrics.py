"""Left-invariant metrics on SE(3): the five families, sampling, validation, network embedding.

A metric is a (..., 6, 6) SPD matrix ``W`` on body twists ``(omega, v)`` (angular first),
``<x, y>_W = x^T W y``, blocks ``[[G, D^T], [D, B]]`` with ``G`` rotational (docs/design.md).

Families (names used in code, data and tables), exactly as docs/design.md writes them:

- ``W0(a, b)  = diag(a I3, b I3)``                         isotropic
- ``WH(H, m)  = diag(H, m I3)``                            centroidal, H principal moments
- ``WB(H, B)  = diag(H, B)``                               B SPD (anisotropic translation)
- ``WC(H, m, Q, c) = [[Q^T H Q - m Q^T C^2 Q, -m Q^T C Q], [m Q^T C Q, m I3]]``,  ``C = hat(c)``
- ``WCB(H, B, Q, c) = [[Q^T (H + C^T B C) Q, Q^T C^T B Q], [Q^T B C Q, Q^T B Q]]``

Both displaced forms are symmetric as written (``C`` is skew, so ``(-m Q^T C Q)^T = m Q^T C Q``),
and they are exactly the pullbacks ``Ad_h^T WH Ad_h`` and ``Ad_h^T WB Ad_h`` by the offset frame
``h = (Q, c)``, ``Ad_h = [[Q, 0], [hat(c) Q, Q]]``: a twist ``xi'`` of the frame ``g h`` is the twist
``Ad_h xi'`` of ``g``, so ``nabla^k V`` and ``E_s`` transform by ``Ad_h^-1`` (see :func:`pullback`).

Units of :func:`sample` (the choice a network is trained on) are documented there.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from se3gym._checks import FLOAT_DTYPES, check_tensor
from se3gym.geometry import so3
from se3gym.geometry.lie import Ad, _skew

FAMILIES = ("W0", "WH", "WB", "WC", "WCB")

# Physical ranges of `sample` (SI). A body is a solid ellipsoid of full length L (longest axis),
# the other semi-axes a fraction ASPECT of the longest; masses and sizes log-uniform.
MASS_RANGE = (1e-3, 10.0)      # kg, gram-scale to kilogram-scale bodies
SIZE_RANGE = (0.01, 1.0)       # m, longest full extent of the body
ASPECT_RANGE = (0.25, 1.0)     # semi-axis / longest semi-axis
B_RATIO_RANGE = (0.25, 4.0)    # eigenvalues of B / m (WB, WCB), log-uniform, random eigenbasis
OFFSET_RADIUS = 1.0            # |c| <= OFFSET_RADIUS * L, uniform in the ball (WC, WCB)

# relative asymmetry tolerated by `check_metric`
SYM_TOL = {torch.float32: 1e-5, torch.float64: 1e-10}


def _float(x: object, like: Tensor | None, dtype: torch.dtype | None) -> Tensor:
    if isinstance(x, Tensor):
        return x
    dt = dtype or (like.dtype if like is not None else torch.float64)
    return torch.as_tensor(x, dtype=dt, device=None if like is None else like.device)


def _positive(x: Tensor, name: str) -> None:
    x = x.detach()
    if not bool(torch.isfinite(x).all()) or not bool((x > 0).all()):
        raise ValueError(f"{name} must be finite and > 0")


def _diag3(h: Tensor) -> Tensor:
    return torch.diag_embed(h)


def _blocks(G: Tensor, Dt: Tensor, D: Tensor, B: Tensor) -> Tensor:
    return torch.cat((torch.cat((G, Dt), -1), torch.cat((D, B), -1)), -2)


def _eye3(like: Tensor, shape: torch.Size) -> Tensor:
    return torch.eye(3, dtype=like.dtype, device=like.device).expand(tuple(shape) + (3, 3))


def W0(a: Tensor | float, b: Tensor | float, *, dtype: torch.dtype | None = None) -> Tensor:
    """Isotropic metric ``diag(a I3, b I3)``.

    Args:
        a: (...) rotational weight [kg m^2] (> 0).
        b: (...) translational weight [kg] (> 0).
        dtype: used only when both are Python numbers (default float64).

    Returns:
        (..., 6, 6).
    """
    a_t = _float(a, b if isinstance(b, Tensor) else None, dtype)
    b_t = _float(b, a_t, dtype)
    check_tensor(a_t, "a"), check_tensor(b_t, "b")
    _positive(a_t, "a"), _positive(b_t, "b")
    a_t, b_t = torch.broadcast_tensors(a_t, b_t)
    diag = torch.stack((a_t, a_t, a_t, b_t, b_t, b_t), -1)
    return torch.diag_embed(diag)


def WH(H: Tensor, m: Tensor | float) -> Tensor:
    """Centroidal principal-axes metric ``diag(H, m I3)``.

    Args:
        H: (..., 3) principal moments of inertia [kg m^2] (> 0).
        m: (...) mass [kg] (> 0).

    Returns:
        (..., 6, 6).
    """
    check_tensor(H, "H", (3,))
    m_t = _float(m, H, None)
    check_tensor(m_t, "m")
    _positive(H, "H"), _positive(m_t, "m")
    m3 = m_t[..., None].expand(m_t.shape + (3,))
    H, m3 = torch.broadcast_tensors(H, m3)
    return torch.diag_embed(torch.cat((H, m3), -1))


def _check_spd3(B: Tensor, name: str) -> None:
    check_tensor(B, name, (3, 3))
    B = B.detach()
    asym = (B - B.transpose(-1, -2)).abs().amax((-2, -1))
    scale = B.abs().amax((-2, -1)).clamp_min(torch.finfo(B.dtype).tiny)
    if B.numel() and float((asym / scale).max()) > SYM_TOL[B.dtype]:
        raise ValueError(f"{name} must be symmetric (relative asymmetry {float((asym / scale).max()):.3g})")
    if B.numel() and bool((torch.linalg.cholesky_ex(B).info != 0).any()):
        raise ValueError(f"{name} must be positive definite")


def WB(H: Tensor, B: Tensor) -> Tensor:
    """Block-diagonal metric ``diag(H, B)`` with anisotropic translational weight.

    Args:
        H: (..., 3) principal moments [kg m^2] (> 0).
        B: (..., 3, 3) SPD translational weight [kg].

    Returns:
        (..., 6, 6).
    """
    check_tensor(H, "H", (3,))
    _positive(H, "H")
    _check_spd3(B, "B")
    G = _diag3(H)
    G, B = torch.broadcast_tensors(G, B)
    Z = torch.zeros_like(G)
    return _blocks(G, Z, Z, B)


def _check_offset(Q: Tensor, c: Tensor) -> None:
    so3.check_rotation(Q, name="Q")
    check_tensor(c, "c", (3,))


def WC(H: Tensor, m: Tensor | float, Q: Tensor, c: Tensor) -> Tensor:
    """Kinetic-energy metric seen from the frame displaced by ``(Q, c)`` (spatial inertia).

    ``[[Q^T H Q - m Q^T C^2 Q, -m Q^T C Q], [m Q^T C Q, m I3]]`` with ``C = hat(c)``; equals
    ``pullback(WH(H, m), (Q, c))``.

    Args:
        H: (..., 3) principal moments at the centre of mass [kg m^2].
        m: (...) mass [kg].
        Q: (..., 3, 3) rotation of the offset frame.
        c: (..., 3) offset of the frame [m].

    Returns:
        (..., 6, 6).
    """
    check_tensor(H, "H", (3,))
    m_t = _float(m, H, None)
    check_tensor(m_t, "m")
    _positive(H, "H"), _positive(m_t, "m")
    _check_offset(Q, c)
    C = _skew(c)
    Qt = Q.transpose(-1, -2)
    mm = m_t[..., None, None]
    CQ = Qt @ C @ Q
    G = Qt @ _diag3(H) @ Q - mm * (Qt @ C @ C @ Q)
    shape = torch.broadcast_shapes(G.shape[:-2], mm.shape[:-2])
    G, CQ = G.expand(shape + (3, 3)), CQ.expand(shape + (3, 3))
    return _blocks(G, -mm * CQ, mm * CQ, mm * _eye3(G, shape))


def WCB(H: Tensor, B: Tensor, Q: Tensor, c: Tensor) -> Tensor:
    """Anisotropic metric seen from the displaced frame ``(Q, c)``.

    ``[[Q^T (H + C^T B C) Q, Q^T C^T B Q], [Q^T B C Q, Q^T B Q]]``; equals ``pullback(WB(H, B), (Q, c))``.

    Args:
        H: (..., 3) principal moments [kg m^2].
        B: (..., 3, 3) SPD translational weight [kg].
        Q: (..., 3, 3) rotation of the offset frame.
        c: (..., 3) offset [m].

    Returns:
        (..., 6, 6).
    """
    check_tensor(H, "H", (3,))
    _positive(H, "H")
    _check_spd3(B, "B")
    _check_offset(Q, c)
    C = _skew(c)
    Ct = C.transpose(-1, -2)
    Qt = Q.transpose(-1, -2)
    G = Qt @ (_diag3(H) + Ct @ B @ C) @ Q
    Dt = Qt @ Ct @ B @ Q
    D = Qt @ B @ C @ Q
    Bq = Qt @ B @ Q
    shape = torch.broadcast_shapes(G.shape[:-2], Dt.shape[:-2], Bq.shape[:-2])
    return _blocks(*(X.expand(shape + (3, 3)) for X in (G, Dt, D, Bq)))


def pullback(W: Tensor, h: Tensor) -> Tensor:
    """Metric seen from the offset frame ``h``: ``Ad_h^T W Ad_h``, (..., 6, 6), (..., 4, 4) -> (..., 6, 6)."""
    check_tensor(W, "W", (6, 6))
    A = Ad(h)
    return A.transpose(-1, -2) @ W @ A


def change_length_unit(W: Tensor, ell: Tensor | float) -> Tensor:
    """Express a metric with lengths in units of ``ell`` metres, divided by ``ell^2``.

    ``W' = S W S / ell^2`` with ``S = diag(I3, ell I3)``: rotational block / ell^2, coupling / ell,
    translational block unchanged. For ``xi' = (omega, v / ell)``: ``xi^T W xi = ell^2 xi'^T W' xi'``.
    """
    check_tensor(W, "W", (6, 6))
    ell_t = _float(ell, W, None)
    _positive(ell_t, "ell")
    s = torch.cat((torch.ones_like(ell_t)[..., None].expand(ell_t.shape + (3,)),
                   ell_t[..., None].expand(ell_t.shape + (3,))), -1)
    return W * (s[..., :, None] * s[..., None, :]) / (ell_t * ell_t)[..., None, None]


# ----------------------------------------------------------------------------------- sampling

def _log_uniform(lo: float, hi: float, shape: tuple[int, ...], gen, dtype) -> Tensor:
    u = torch.rand(shape, generator=gen, dtype=dtype)
    return torch.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))


def sample_params(n: int, generator: torch.Generator | None = None,
                  dtype: torch.dtype = torch.float64) -> dict[str, Tensor]:
    """Draw ``n`` physical rigid bodies (SI units); :func:`sample` builds metrics from them.

    Returns a dict of tensors:
        ``m`` (n,) mass [kg], log-uniform in ``MASS_RANGE``;
        ``L`` (n,) longest full extent [m], log-uniform in ``SIZE_RANGE``;
        ``axes`` (n, 3) ellipsoid semi-axes [m]: ``L/2`` times ratios uniform in ``ASPECT_RANGE``
        (rescaled so the longest is exactly ``L/2``; which axis is longest is random);
        ``H`` (n, 3) principal moments of the solid ellipsoid, ``m (b^2 + c^2)/5`` etc. [kg m^2];
        ``B`` (n, 3, 3) ``m U diag(beta) U^T``, beta log-uniform in ``B_RATIO_RANGE``, U uniform [kg];
        ``Q`` (n, 3, 3) uniform on SO(3); ``c`` (n, 3) uniform in the ball of radius
        ``OFFSET_RADIUS * L`` [m].
    """
    if dtype not in FLOAT_DTYPES:
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    if not isinstance(n, int) or n < 0:
        raise ValueError(f"n must be a non-negative int, got {n!r}")
    g = generator
    m = _log_uniform(*MASS_RANGE, (n,), g, dtype)
    L = _log_uniform(*SIZE_RANGE, (n,), g, dtype)
    r = ASPECT_RANGE[0] + (ASPECT_RANGE[1] - ASPECT_RANGE[0]) * torch.rand((n, 3), generator=g, dtype=dtype)
    axes = 0.5 * L[:, None] * r / r.amax(-1, keepdim=True)
    sq = axes * axes
    H = m[:, None] * (sq.sum(-1, keepdim=True) - sq) / 5.0
    beta = _log_uniform(*B_RATIO_RANGE, (n, 3), g, dtype)
    U = so3.sample_uniform((n,), g, dtype)
    B = m[:, None, None] * (U * beta[:, None, :]) @ U.transpose(-1, -2)
    B = 0.5 * (B + B.transpose(-1, -2))
    Q = so3.sample_uniform((n,), g, dtype)
    direction = torch.randn((n, 3), generator=g, dtype=dtype)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    radius = OFFSET_RADIUS * L * torch.rand((n,), generator=g, dtype=dtype) ** (1.0 / 3.0)
    c = radius[:, None] * direction
    return {"m": m, "L": L, "axes": axes, "H": H, "B": B, "Q": Q, "c": c}


def from_params(family: str, p: dict[str, Tensor]) -> Tensor:
    """SI metric of ``family`` for the bodies ``p`` of :func:`sample_params`, (n, 6, 6)."""
    if family == "W0":
        return W0(p["H"].mean(-1), p["m"])
    if family == "WH":
        return WH(p["H"], p["m"])
    if family == "WB":
        return WB(p["H"], p["B"])
    if family == "WC":
        return WC(p["H"], p["m"], p["Q"], p["c"])
    if family == "WCB":
        return WCB(p["H"], p["B"], p["Q"], p["c"])
    raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")


def sample(family: str, n: int, generator: torch.Generator | None = None,
           dtype: torch.dtype = torch.float64, *, units: str = "body",
           max_cond: float | None = None) -> Tensor:
    """Sample ``n`` metrics of ``family`` from physical rigid bodies (:func:`sample_params`).

    Units. ``units="si"`` returns the kinetic-energy metric in kg and m. Its condition number
    grows like ``1/L^2`` and spans 5 to 3e6 over gram-to-kilogram, centimetre-to-metre bodies
    (median ~2e3): too wide for a network input and for float32 solves. ``units="body"``
    (default) divides by the mass and measures lengths in body lengths L, i.e.
    ``change_length_unit(W_si / m, L)``: the rotational block is ``H/(m L^2)`` in
    [0.00625, 0.1], the coupling ``c/L`` at most 1 in size, the translational block ``B/m`` has
    eigenvalues in [0.25, 4]. Nothing is lost: optimal curves do not change under
    ``W -> lambda W``, and a problem with displacements in body lengths is the SI problem with
    positions scaled by L (convert back with ``change_length_unit(W, 1/L)``, times m).
    Condition numbers in body units, min / 5 % / median / 95 % / max over 20000 draws (seed 0):
    W0 10 / 11.5 / 15 / 22 / 26, WH 10 / 12 / 21 / 57 / 149, WB 3.4 / 13.5 / 48 / 145 / 512,
    WC 11 / 23 / 53 / 142 / 431, WCB 3.9 / 28 / 102 / 326 / 1.7e3.

    Args:
        family: one of ``FAMILIES``.
        n: number of samples.
        generator: torch generator (reproducible draws).
        dtype: float32 or float64 (the sampling itself runs in this dtype).
        units: ``"body"`` or ``"si"``.
        max_cond: if given, redraw samples whose spectral condition number exceeds it.

    Returns:
        (n, 6, 6) SPD metrics.
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if units not in ("body", "si"):
        raise ValueError(f"units must be 'body' or 'si', got {units!r}")
    if max_cond is not None and not max_cond > 1.0:
        raise ValueError(f"max_cond must be > 1, got {max_cond}")

    def draw(k: int) -> Tensor:
        p = sample_params(k, generator, dtype)
        W = from_params(family, p)
        return change_length_unit(W / p["m"][:, None, None], p["L"]) if units == "body" else W

    W = draw(n)
    if max_cond is None:
        return W
    for _ in range(100):
        bad = ~well_conditioned(W, max_cond)
        if not bool(bad.any()):
            return W
        W = W.clone()
        W[bad] = draw(int(bad.sum()))
    raise ValueError(f"could not draw {n} {family} metrics with condition number <= {max_cond:g}")


# ------------------------------------------------------------------- checks and embedding

def regularize(W: Tensor, delta: float = 0.0) -> Tensor:
    """``(W + W^T)/2 + delta I`` for (..., 6, 6) ``W``."""
    check_tensor(W, "W", (6, 6))
    eye = torch.eye(6, dtype=W.dtype, device=W.device)
    return 0.5 * (W + W.transpose(-1, -2)) + delta * eye


_TRIL = torch.tril_indices(6, 6)


def embed(W: Tensor, delta: float = 1e-6) -> Tensor:
    """Network embedding: ``vech`` of the lower Cholesky factor of ``regularize(W, delta)``.

    Order: row-major over the lower triangle, ``(0,0), (1,0), (1,1), (2,0), (2,1), (2,2), ...,
    (5,5)`` (``torch.tril_indices(6, 6)``). ``delta`` is absolute, in the units of ``W``.

    Args:
        W: (..., 6, 6) SPD metric.
        delta: ridge added before the factorisation.

    Returns:
        (..., 21).
    """
    Wr = regularize(W, delta)
    L, info = torch.linalg.cholesky_ex(Wr)
    if bool((info != 0).any()):
        raise ValueError("W + delta I is not positive definite; cannot embed")
    return L[..., _TRIL[0], _TRIL[1]]


def unembed(z: Tensor) -> Tensor:
    """Inverse of :func:`embed`: (..., 21) -> (..., 6, 6) ``L L^T``."""
    check_tensor(z, "z", (21,))
    L = z.new_zeros(z.shape[:-1] + (6, 6))
    L[..., _TRIL[0], _TRIL[1]] = z
    return L @ L.transpose(-1, -2)


def condition_number(W: Tensor) -> Tensor:
    """Spectral condition number ``lambda_max / lambda_min`` of ``sym(W)``, (..., 6, 6) -> (...).

    ``inf`` where ``sym(W)`` is not positive definite.
    """
    check_tensor(W, "W", (6, 6))
    lam = torch.linalg.eigvalsh(0.5 * (W + W.transpose(-1, -2)))
    lo, hi = lam[..., 0], lam[..., -1]
    return torch.where(lo > 0, hi / torch.where(lo > 0, lo, torch.ones_like(lo)),
                       torch.full_like(lo, math.inf))


def well_conditioned(W: Tensor, max_cond: float) -> Tensor:
    """(...) bool mask: ``condition_number(W) <= max_cond`` (use it to filter a batch)."""
    return condition_number(W) <= max_cond


def check_metric(W: object, name: str = "W") -> Tensor:
    """Raise ``ValueError`` naming the problem unless ``W`` is a finite symmetric PD (..., 6, 6).

    Symmetry is relative: ``max|W - W^T| <= SYM_TOL[dtype] * max|W|`` per matrix. Returns ``W``.
    """
    if isinstance(W, Tensor) and W.dim() >= 2 and tuple(W.shape[-2:]) != (6, 6):
        raise ValueError(f"{name} must have shape (..., 6, 6), got {tuple(W.shape)}")
    check_tensor(W, name, (6, 6))
    if W.numel() == 0:
        return W
    Wd = W.detach()
    asym = (Wd - Wd.transpose(-1, -2)).abs().amax((-2, -1))
    scale = Wd.abs().amax((-2, -1)).clamp_min(torch.finfo(W.dtype).tiny)
    metric_error(name, W.dtype, float((asym / scale).max()), None)
    if bool((torch.linalg.cholesky_ex(Wd).info != 0).any()):
        metric_error(name, W.dtype, 0.0, float(torch.linalg.eigvalsh(0.5 * (Wd + Wd.transpose(-1, -2)))[..., 0].min()))
    return W


def metric_error(name: str, dtype: torch.dtype, asymmetry: float, smallest_eigenvalue: float | None) -> None:
    """Raise :func:`check_metric`'s ``ValueError`` for a relative ``asymmetry`` above ``SYM_TOL``
    or a ``smallest_eigenvalue`` <= 0 (None: not known to fail); nothing otherwise. Shared with the
    compiled check of small CPU batches (``se3gym.generator._feature_kernels``)."""
    if asymmetry > SYM_TOL[dtype]:
        raise ValueError(f"{name} is not symmetric (relative asymmetry {asymmetry:.3g} > {SYM_TOL[dtype]:g})")
    if smallest_eigenvalue is not None and not smallest_eigenvalue > 0:
        raise ValueError(f"{name} is not positive definite (smallest eigenvalue {smallest_eigenvalue:.3g})")
