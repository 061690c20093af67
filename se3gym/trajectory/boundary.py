"""Boundary data of a planning problem: end poses and twist derivatives at both ends."""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from se3gym._checks import broadcast_shapes, check_tensor
from se3gym.geometry import se3

_TWISTS = ("xi0", "xiT", "dxi0", "dxiT")


def _tail(name: str) -> int:
    return 1 if name in _TWISTS else 2


@dataclass(frozen=True, eq=False)
class Boundary:
    """Boundary data ``(g0, gT, xi0, xiT, dxi0, dxiT)``, batched over leading dims.

    Args:
        g0, gT: (..., 4, 4) start and goal poses in SE(3) (world frame, m).
        xi0, xiT: (..., 6) body twists at t = 0 and t = T [rad/s, m/s]; default zero (rest).
        dxi0, dxiT: (..., 6) their time derivatives [rad/s^2, m/s^2]; default zero.

    All fields share one dtype and device; their batch dims must broadcast. Order ``s`` uses
    ``xi^(k)`` for ``k <= s - 2`` (s = 3: twists and their derivatives, s = 2: twists only).
    """

    g0: Tensor
    gT: Tensor
    xi0: Tensor | None = None
    xiT: Tensor | None = None
    dxi0: Tensor | None = None
    dxiT: Tensor | None = None

    def __post_init__(self) -> None:
        se3.check_pose(self.g0, name="g0")
        se3.check_pose(self.gT, name="gT")
        dtype, device = self.g0.dtype, self.g0.device
        for name in ("gT",) + _TWISTS:
            v = getattr(self, name)
            if v is None:
                object.__setattr__(self, name, torch.zeros(6, dtype=dtype, device=device))
                continue
            check_tensor(v, name, (6,) if name in _TWISTS else (4, 4))
            if v.dtype != dtype or v.device != device:
                raise ValueError(f"{name} must have the dtype/device of g0 ({dtype}, {device}), "
                                 f"got {v.dtype}, {v.device}")
        try:
            self.shape
        except RuntimeError:
            shapes = {f.name: tuple(getattr(self, f.name).shape) for f in fields(self)}
            raise ValueError(f"boundary fields do not broadcast to one batch shape: {shapes}") from None

    @classmethod
    def _trusted(cls, g0: Tensor, gT: Tensor, xi0: Tensor, xiT: Tensor, dxi0: Tensor, dxiT: Tensor) -> "Boundary":
        """A Boundary of fields already validated (e.g. derived from a checked one), without the
        checks of ``__post_init__`` (they cost more than a small plan)."""
        b = object.__new__(cls)
        for name, v in zip(("g0", "gT") + _TWISTS, (g0, gT, xi0, xiT, dxi0, dxiT)):
            object.__setattr__(b, name, v)
        return b

    @property
    def shape(self) -> torch.Size:
        """Broadcast batch shape of all fields."""
        return broadcast_shapes(self.g0.shape[:-2], self.gT.shape[:-2],
                                      *(getattr(self, n).shape[:-1] for n in _TWISTS))

    @property
    def dtype(self) -> torch.dtype:
        return self.g0.dtype

    @property
    def device(self) -> torch.device:
        return self.g0.device

    @classmethod
    def rest(cls, g0: Tensor, gT: Tensor) -> "Boundary":
        """Rest-to-rest boundary (all twist data zero)."""
        return cls(g0, gT)

    def relative(self) -> Tensor:
        """(..., 4, 4) relative pose ``g0^-1 gT`` (the problem from the identity)."""
        return se3.inverse(self.g0) @ self.gT

    def derivative(self, k: int, end: str) -> Tensor:
        """``xi^(k)`` at ``end`` (``"start"`` or ``"end"``), k in {0, 1}, (..., 6)."""
        if k not in (0, 1) or end not in ("start", "end"):
            raise ValueError(f"need k in (0, 1) and end in ('start', 'end'), got {k!r}, {end!r}")
        return getattr(self, ("xi" if k == 0 else "dxi") + ("0" if end == "start" else "T"))

    def expand(self, shape) -> "Boundary":
        """All fields broadcast to batch ``shape``."""
        shape = torch.Size(shape)
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.expand(shape + v.shape[-_tail(f.name):])
        return Boundary(**out)

    def __getitem__(self, idx) -> "Boundary":
        b = self.expand(self.shape)
        if not isinstance(idx, tuple):
            idx = (idx,)
        out = {}
        for f in fields(b):
            v = getattr(b, f.name)
            out[f.name] = v[idx + (Ellipsis,) + (slice(None),) * _tail(f.name)]
        return Boundary(**out)

    def to(self, *args, **kwargs) -> "Boundary":
        return Boundary(**{f.name: getattr(self, f.name).to(*args, **kwargs) for f in fields(self)})
