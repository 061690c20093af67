"""Input validation shared by the public functions of se3gym.

Public functions check trailing shapes and dtypes here and raise ``ValueError`` naming what is
wrong; inner helpers trust their callers.
"""
from __future__ import annotations

import torch
from torch import Tensor

FLOAT_DTYPES = (torch.float32, torch.float64)


def broadcast_shapes(*shapes) -> torch.Size:
    """``torch.broadcast_shapes`` with a fast path for equal shapes (the common case: ~0.3 us
    instead of ~10 us, which adds up in a single small plan). Raises ``RuntimeError`` as torch does."""
    first = shapes[0]
    if all(s == first for s in shapes[1:]):
        return torch.Size(first)
    return torch.broadcast_shapes(*shapes)


def check_tensor(x: object, name: str, trailing: tuple[int, ...] = (), *, finite: bool = True) -> Tensor:
    """Check that ``x`` is a float32/float64 tensor whose trailing dims equal ``trailing``.

    Args:
        x: the value to check.
        name: how the value is called in the error message.
        trailing: expected trailing shape, e.g. ``(6,)`` for twists or ``(4, 4)`` for poses.
        finite: also reject NaN and Inf entries.

    Returns:
        ``x`` unchanged.
    """
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dtype not in FLOAT_DTYPES:
        raise ValueError(f"{name} must be float32 or float64, got {x.dtype}")
    n = len(trailing)
    if x.dim() < n or tuple(x.shape[x.dim() - n:]) != tuple(trailing):
        want = "(..., " + ", ".join(str(t) for t in trailing) + ")" if n else "(...)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    if finite and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or Inf")
    return x


def check_positive(x: object, name: str) -> None:
    """Raise ``ValueError`` unless ``x`` (a number or tensor) is finite and > 0 everywhere."""
    t = torch.as_tensor(x)
    if not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
        raise ValueError(f"{name} must be finite and > 0, got {x}")
