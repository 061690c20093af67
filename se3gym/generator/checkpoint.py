"""Generator checkpoints: one file format for training snapshots and the shipped model.

The format only (read, validate, write, load weights into a built model); building a
:class:`~se3gym.generator.Generator` from a file is ``Generator.load`` / ``Generator.from_checkpoint``
(this module imports no model, so the model imports it one way).

A checkpoint is ``torch.save`` of a plain dict (loads with ``torch.load(..., weights_only=True)``)::

    format      "se3gym-generator"
    version     FORMAT_VERSION
    generator   GeneratorConfig.to_dict()
    state_dict  float32 tensors of Generator.state_dict()
    meta        str/int/float/list/dict only: data version, metrics, training config, ...
    (training snapshots add "optimizer", "multipliers", "step", "elapsed_s")

Writes are atomic (temporary file in the same folder, fsync, ``os.replace``). Loading checks the file
exists, unpickles (weights-only), and checks format, version, config, keys and shapes; every failure
is a ``ValueError`` (``FileNotFoundError`` for a missing file) naming the file and what is wrong.
"""
from __future__ import annotations

from se3gym._io import atomic_write

from pathlib import Path

import torch

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the format module sits below the model: it builds nothing itself
    from se3gym.generator.model import Generator

FORMAT = "se3gym-generator"
FORMAT_VERSION = 1


def atomic_save(obj: object, path: str | Path) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (readers never see half a file)."""
    return atomic_write(path, lambda f: torch.save(obj, f))


def payload(gen: "Generator", meta: dict | None = None) -> dict:
    """The checkpoint dict of ``gen`` (float32 weights, on the CPU)."""
    sd = {k: v.detach().to("cpu", torch.float32).clone() for k, v in gen.state_dict().items()}
    return {"format": FORMAT, "version": FORMAT_VERSION, "generator": gen.cfg.to_dict(),
            "state_dict": sd, "meta": dict(meta or {})}


def save(gen: "Generator", path: str | Path, meta: dict | None = None) -> Path:
    """Write the model-only checkpoint of ``gen`` to ``path`` (atomic)."""
    return atomic_save(payload(gen, meta), path)


def read(path: str | Path) -> dict:
    """Load and validate the checkpoint dict at ``path`` (no model built); a missing path that
    starts with ``assets/`` names the shipped checkpoint (``se3gym.paths.resolve``)."""
    from se3gym.paths import resolve

    path = resolve(path)
    if not path.exists():
        raise FileNotFoundError(f"generator checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, foreign pickle, ...: torch raises several types
        raise ValueError(f"generator checkpoint {path} is corrupt or not a torch file "
                         f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(obj, dict):
        raise ValueError(f"generator checkpoint {path} holds a {type(obj).__name__}, expected a dict")
    if obj.get("format") != FORMAT:
        raise ValueError(f"{path} is not a generator checkpoint (format {obj.get('format')!r}, "
                         f"expected {FORMAT!r})")
    if obj.get("version") != FORMAT_VERSION:
        raise ValueError(f"generator checkpoint {path} has version {obj.get('version')!r}; this "
                         f"se3gym reads version {FORMAT_VERSION}: retrain or export it again")
    for key in ("generator", "state_dict"):
        if not isinstance(obj.get(key), dict):
            raise ValueError(f"generator checkpoint {path} lacks {key!r}")
    return obj


def load_weights(gen: "Generator", obj: dict, path: str | Path = "<checkpoint>") -> "Generator":
    """Load a validated checkpoint dict's weights into ``gen`` (built from its config), checking the
    keys and shapes against the code; returns ``gen`` in eval mode with ``gen.meta`` set."""
    want = gen.state_dict()
    have = obj["state_dict"]
    missing = sorted(set(want) - set(have))
    unexpected = sorted(set(have) - set(want))
    if missing or unexpected:
        raise ValueError(f"generator checkpoint {path} does not match the code: missing keys "
                         f"{missing[:8]}{'...' if len(missing) > 8 else ''}, unexpected keys "
                         f"{unexpected[:8]}{'...' if len(unexpected) > 8 else ''}")
    bad = [f"{k}: file {tuple(have[k].shape)} vs code {tuple(v.shape)}" for k, v in want.items()
           if not isinstance(have[k], torch.Tensor) or have[k].shape != v.shape]
    if bad:
        raise ValueError(f"generator checkpoint {path} has wrong shapes: " + "; ".join(bad[:8]))
    gen.load_state_dict({k: v.to(want[k].dtype) for k, v in have.items()})
    gen.eval()
    gen.meta = dict(obj.get("meta", {}))
    return gen
