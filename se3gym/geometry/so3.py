"""The rotation group SO(3): exponential, logarithm, left Jacobian, membership checks, sampling.

Rotation vectors ``w`` are (..., 3) in rad; rotations ``R`` are (..., 3, 3). All functions are
batched over leading dims, keep dtype/device, and have finite gradients at ``w = 0``
(see ``_series.py`` for how the small-angle branches are built and where they switch).
"""
from __future__ import annotations

import torch
from torch import Tensor

from se3gym._checks import check_tensor
from se3gym.geometry import _series

# Tolerance of `is_rotation` / `check_rotation` on max |R^T R - I| and on det: loose enough for
# products of many float32 exponentials, tight enough to catch a wrong matrix.
DEFAULT_TOL = {torch.float32: 1e-4, torch.float64: 1e-8}

# log(R) takes the rotation axis from the symmetric part of R when cos(theta) < LOG_PI_SWITCH
# (theta > ~134 deg), where (R - R^T)/(2 sin theta) loses accuracy (error ~ eps/sin theta); the
# antisymmetric form is as good or better below. Measured crossover (both dtypes) near
# cos theta = -0.7, see `python -m se3gym.geometry._measure`.
LOG_PI_SWITCH = {torch.float32: -0.7, torch.float64: -0.7}


def _eye(like: Tensor) -> Tensor:
    return torch.eye(3, dtype=like.dtype, device=like.device).expand(like.shape[:-1] + (3, 3))


def _outer(a: Tensor, b: Tensor) -> Tensor:
    return a.unsqueeze(-1) * b.unsqueeze(-2)


_BASIS: dict = {}


def _basis(like: Tensor) -> Tensor:
    """(4, 9) rows: hat(e_x), hat(e_y), hat(e_z) and I, flattened (cached per dtype/device)."""
    key = (like.dtype, like.device)
    if key not in _BASIS:
        E = torch.zeros(4, 3, 3, dtype=like.dtype, device=like.device)
        for k, (i, j) in enumerate(((2, 1), (0, 2), (1, 0))):
            E[k, i, j], E[k, j, i] = 1.0, -1.0
        E[3] = torch.eye(3, dtype=like.dtype, device=like.device)
        _BASIS[key] = E.reshape(4, 9)
    return _BASIS[key]


def _quadratic(w: Tensor, t: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """``I + b hat(w) + c hat(w)^2 = (1 - c t) I + b hat(w) + c w w^T`` with one small matmul.

    Args: w (..., 3), t = |w|^2 (...), b and c (...). Returns (..., 3, 3).
    """
    coeff = torch.cat((b.unsqueeze(-1) * w, (1.0 - c * t).unsqueeze(-1)), -1)
    M = (coeff @ _basis(w)).unflatten(-1, (3, 3))
    return M + _outer(c.unsqueeze(-1) * w, w)


def _exp(w: Tensor) -> Tensor:
    t = (w * w).sum(-1)
    AB = _series.evaluate_many(("sinc", "cosc"), t)
    return _quadratic(w, t, AB[..., 0], AB[..., 1])


def exp(w: Tensor) -> Tensor:
    """Exponential map so(3) -> SO(3), Rodrigues' formula.

    Args:
        w: (..., 3) rotation vector [rad], finite.

    Returns:
        (..., 3, 3) rotation matrix ``I + sin(t)/t hat(w) + (1 - cos t)/t^2 hat(w)^2``, ``t = |w|``.
    """
    check_tensor(w, "w", (3,))
    return _exp(w)


def _log(R: Tensor) -> Tensor:
    s = 0.5 * torch.stack(
        (R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1
    )  # sin(theta) * axis
    c = torch.clamp(0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0), -1.0, 1.0)
    s2 = (s * s).sum(-1)
    small = (s2 < _series.SWITCH["log_scale"][R.dtype][0]) & (c > 0)
    near_pi = c < LOG_PI_SWITCH[R.dtype]
    general = ~(small | near_pi)

    # theta / sin(theta): series in sin^2 near 0, atan2 elsewhere (placeholder r = 1 off-branch)
    r = torch.sqrt(torch.where(general, s2, torch.ones_like(s2)))
    scale = torch.where(small, _series.series("log_scale", s2), torch.atan2(r, c) / r)
    w_regular = scale[..., None] * s
    if _series._plain(R) and not bool(near_pi.any()):  # no rotation near pi: skip that branch
        return w_regular

    # near pi: axis from the symmetric part (R + R^T)/2 - c I = (1 - c) u u^T; the sign from s
    c_pi = torch.where(near_pi, c, -torch.ones_like(c))  # placeholder c = -1 keeps 1 - c = 2
    M = 0.5 * (R + R.transpose(-1, -2)) - c_pi[..., None, None] * _eye(s)
    d0, d1, d2 = M[..., 0, 0], M[..., 1, 1], M[..., 2, 2]
    # column of the largest diagonal entry (>= (1 - c)/3 > 0); comparisons beat argmax here
    pick0 = (d0 >= d1) & (d0 >= d2)
    pick1 = ~pick0 & (d1 >= d2)
    col = torch.where(pick0[..., None], M[..., 0], torch.where(pick1[..., None], M[..., 1], M[..., 2]))
    d_k = torch.where(pick0, d0, torch.where(pick1, d1, d2))
    u = col / torch.sqrt(torch.clamp(d_k * (1.0 - c_pi), min=torch.finfo(R.dtype).tiny))[..., None]
    u = torch.where(((u * s).sum(-1) < 0)[..., None], -u, u)
    r_pi = torch.sqrt(torch.where(near_pi, s2, torch.ones_like(s2)))
    w_pi = torch.atan2(r_pi, c_pi)[..., None] * u
    return torch.where(near_pi[..., None], w_pi, w_regular)


def log(R: Tensor, *, check: bool = True) -> Tensor:
    """Logarithm SO(3) -> so(3), principal branch (``|w| <= pi``).

    Near ``theta = pi`` the axis comes from the symmetric part of ``R`` (accurate to rounding
    there); at exactly ``pi`` either sign is a valid logarithm.

    Args:
        R: (..., 3, 3) rotation matrix.
        check: also verify ``R`` is a rotation within ``DEFAULT_TOL`` (shape and finiteness are
            always checked).

    Returns:
        (..., 3) rotation vector [rad].
    """
    if check:
        check_rotation(R)
    else:
        check_tensor(R, "R", (3, 3))
    return _log(R)


def left_jacobian(w: Tensor) -> Tensor:
    """Left Jacobian ``J_l(w) = sum_k hat(w)^k/(k+1)! = I + (1-cos t)/t^2 hat(w) + (t-sin t)/t^3 hat(w)^2``.

    It satisfies ``exp(w + e) = exp(J_l(w) e) exp(w) + O(e^2)``.

    Args:
        w: (..., 3) rotation vector [rad].

    Returns:
        (..., 3, 3).
    """
    check_tensor(w, "w", (3,))
    return _left_jacobian(w)


def _left_jacobian(w: Tensor) -> Tensor:
    t = (w * w).sum(-1)
    BC = _series.evaluate_many(("cosc", "sinc3"), t)
    return _quadratic(w, t, BC[..., 0], BC[..., 1])


def left_jacobian_inv(w: Tensor) -> Tensor:
    """Inverse left Jacobian ``I - hat(w)/2 + (1/t^2 - cot(t/2)/(2t)) hat(w)^2``, for ``|w| < 2 pi``.

    Args:
        w: (..., 3) rotation vector [rad].

    Returns:
        (..., 3, 3).
    """
    check_tensor(w, "w", (3,))
    t = (w * w).sum(-1)
    D = _series.evaluate("jinv", t)
    return _quadratic(w, t, torch.full_like(t, -0.5), D)


def _rotation_errors(R: Tensor) -> tuple[Tensor, Tensor]:
    """(max |R^T R - I|, det R - 1) per matrix; det as the triple product of the rows."""
    orth = (R.transpose(-1, -2) @ R - _eye(R[..., 0])).abs().amax((-2, -1))
    det = (R[..., 0, :] * torch.linalg.cross(R[..., 1, :], R[..., 2, :], dim=-1)).sum(-1)
    return orth, det - 1.0


def is_rotation(R: Tensor, tol: float | None = None) -> Tensor:
    """(..., 3, 3) -> (...) bool: finite, ``max|R^T R - I| <= tol`` and ``|det R - 1| <= tol``.

    ``tol`` defaults to ``DEFAULT_TOL[R.dtype]``.
    """
    check_tensor(R, "R", (3, 3), finite=False)
    tol = DEFAULT_TOL[R.dtype] if tol is None else tol
    orth, det = _rotation_errors(R)
    return (orth <= tol) & (det.abs() <= tol)  # NaN compares False


def check_rotation(R: Tensor, tol: float | None = None, name: str = "R") -> Tensor:
    """Raise ``ValueError`` naming the problem unless every ``R`` is a rotation; return ``R``."""
    check_tensor(R, name, (3, 3))
    tol = DEFAULT_TOL[R.dtype] if tol is None else tol
    if R.numel() == 0:
        return R
    orth, det = _rotation_errors(R.detach())
    if float(torch.maximum(orth.amax(), det.abs().amax())) <= tol:
        return R
    if float(orth.amax()) > tol:
        raise ValueError(f"{name} is not orthonormal: max |R^T R - I| = {float(orth.amax()):.3g} > {tol:g}")
    worst = det.flatten()[det.abs().flatten().argmax()]
    raise ValueError(f"{name} has det {float(worst) + 1.0:.6g}, expected +1")


def sample_uniform(shape: tuple[int, ...] | int, generator: torch.Generator | None = None,
                   dtype: torch.dtype = torch.float64) -> Tensor:
    """Rotations uniform (Haar) on SO(3): a normalised 4-d Gaussian is a uniform unit quaternion.

    Args:
        shape: leading shape of the output.
        generator: torch generator for reproducibility.
        dtype: float32 or float64.

    Returns:
        (*shape, 3, 3) rotation matrices.
    """
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    q = torch.randn(shape + (4,), generator=generator, dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    a, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            torch.stack((1 - 2 * (y * y + z * z), 2 * (x * y - a * z), 2 * (x * z + a * y)), -1),
            torch.stack((2 * (x * y + a * z), 1 - 2 * (x * x + z * z), 2 * (y * z - a * x)), -1),
            torch.stack((2 * (x * z - a * y), 2 * (y * z + a * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        -2,
    )
