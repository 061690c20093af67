"""Distillation targets (beyond the paper): the energy-refined plans of a generator, for training.

The raw network's objective stays well above the optimum on the frame-dependent metric families
(WB, WCB; ``assets/MODEL.md``) although ``plan(..., refine="optimal")`` reaches the reference
optimizer's objective within a few per cent. The refined plans are therefore good supervision:
:func:`make_targets` runs ``propose(..., refine="optimal")`` over a problem set in batches and keeps
the refined head output ``c*`` and raw duration ``tau*`` per problem; training with
``train.distill`` (:mod:`se3gym.generator.train`) adds

    w_distill * mean_i ( sum_j da_ij^T W_i da_ij / sum_j a*_ij^T W_i a*_ij  +  (tau_i - tau*_i)^2 )

over a minibatch of the target set, next to the usual losses: ``a`` are the network plan's
normalised coefficients (columns j: the twist profile in normalised time), ``a*`` those of the
target (its ``c*`` completed at its duration), ``da = a - a*``; the relative W-weighted error, so
the metric's heavy directions count as they do in the energy.

``python -m se3gym.generator.distill --data DIR --out FILE`` (:func:`main`) writes the targets of a dataset
split, with a progress bar; a partial file is resumed where it stopped (atomic writes after every
batch), and a file made by another generator, split or refinement setting is refused.
"""
from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import torch
from torch import Tensor

from se3gym.generator import checkpoint as ckpt

FORMAT = "se3gym-distill-targets"
VERSION = 1
FIELDS = ("g", "xi0", "xiT", "dxi0", "dxiT", "W")  # the ProblemSet fields a target set keeps


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def distill_loss(a: Tensor, tau: Tensor, a_star: Tensor, tau_star: Tensor, W: Tensor) -> Tensor:
    """Per-problem distillation loss (B,) of normalised coefficients ``a`` (B, 6, n+1) and raw
    durations ``tau`` (B,) against the targets' ``a_star``, ``tau_star``, metrics ``W`` (B, 6, 6)
    (module docstring)."""
    def wnorm(x: Tensor) -> Tensor:
        return (x * (W @ x)).sum((-2, -1))  # sum_j x_j^T W x_j

    return wnorm(a - a_star) / wnorm(a_star).clamp_min(1e-12) + (tau - tau_star).square()


def target_coefficients(gen, boundary, c_star: Tensor, tau_star: Tensor, log_g: Tensor) -> Tensor:
    """Normalised coefficients ``a*`` (B, 6, n+1) of targets ``(c*, tau*)`` (no gradient)."""
    from se3gym.trajectory import T_EPS, duration

    with torch.no_grad():
        return gen.coefficients(c_star, boundary, duration(tau_star, T_EPS, gen.cfg.limits.T_max), log_g.detach())


def make_targets(gen, problems, out: Path, *, batch: int = 256, meta: dict | None = None,
                 progress: bool = True) -> dict:
    """Targets of every problem of ``problems`` (a :class:`~se3gym.generator.data.ProblemSet`) from
    ``gen.propose(..., refine="optimal")``, written to ``out`` (resumed if ``out`` holds a partial run
    with the same ``meta``). Returns the finished payload."""
    from tqdm.auto import tqdm

    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    out = Path(out)
    meta = dict(meta or {})
    n = len(problems)
    done, c_parts, tau_parts, err_parts = 0, [], [], []
    if out.exists():
        old = load_targets(out, complete=False)
        if old["meta"] != meta or old["n"] != n:
            raise ValueError(f"{out} holds targets of another run ({_diff(old['meta'], meta) or 'size'}); "
                             f"remove it or choose another --out")
        done = int(old["done"])
        c_parts, tau_parts, err_parts = [old["c"][:done]], [old["tau"][:done]], [old["pose_error"][:done]]
    bar = tqdm(total=n, initial=done, disable=not progress, desc="distill targets", dynamic_ncols=True)
    dtype = gen.net.input_shift.dtype
    while done < n:
        sub = problems[done:done + batch]
        bd = sub.boundary()
        W = sub.W
        bd, W = bd.to(dtype), W.to(dtype)
        prop = gen.propose(bd, W, refine="optimal", warn=False)
        c_parts.append(prop.c.detach().to(torch.float32))
        tau_parts.append(prop.tau.detach().to(torch.float32))
        err_parts.append(prop.info.pose_error.detach().to(torch.float32))
        done += len(sub)
        _write(out, problems, torch.cat(c_parts), torch.cat(tau_parts), torch.cat(err_parts), done, meta)
        bar.update(len(sub))
    bar.close()
    return load_targets(out)


def _write(out: Path, problems, c: Tensor, tau: Tensor, err: Tensor, done: int, meta: dict) -> None:
    payload = {"format": FORMAT, "version": VERSION, "meta": meta, "n": len(problems), "done": done,
               "problems": {k: getattr(problems, k) for k in FIELDS},
               "c": c, "tau": tau, "pose_error": err}
    ckpt.atomic_save(payload, out)


def _diff(a: dict, b: dict) -> str:
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in keys[:4])


def load_targets(path: str | Path, complete: bool = True) -> dict:
    """Read a targets file (``torch.load(..., weights_only=True)``); ``ValueError`` naming what is
    wrong (not a targets file, another version, unfinished when ``complete``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"distillation targets not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001  (a corrupt file: say which)
        raise ValueError(f"{path} is not a readable targets file: {exc}") from exc
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise ValueError(f"{path} is not a distillation targets file (format {obj.get('format') if isinstance(obj, dict) else type(obj).__name__!r})")
    if obj.get("version") != VERSION:
        raise ValueError(f"{path} has targets version {obj.get('version')}, this code reads {VERSION}")
    if complete and obj["done"] < obj["n"]:
        raise ValueError(f"{path} is unfinished ({obj['done']} of {obj['n']} problems): run "
                         f"'python -m se3gym.generator.distill' again to finish it")
    return obj


class TargetSet:
    """A finished targets file as tensors, for minibatches: ``batch(idx, dtype)`` ->
    ``(Boundary, W, c*, tau*)``."""

    def __init__(self, path: str | Path):
        obj = load_targets(path)
        self.meta, self.path = obj["meta"], str(path)
        self._p = obj["problems"]
        self.c, self.tau = obj["c"], obj["tau"]
        for k in FIELDS:
            if self._p[k].shape[0] != obj["n"]:
                raise ValueError(f"{path}: field {k} has {self._p[k].shape[0]} rows, expected {obj['n']}")
        if not (torch.isfinite(self.c).all() and torch.isfinite(self.tau).all()):
            raise ValueError(f"{path}: non-finite targets")

    def __len__(self) -> int:
        return int(self.c.shape[0])

    def batch(self, idx: Tensor, dtype: torch.dtype):
        from se3gym.trajectory import Boundary

        p = {k: self._p[k][idx].to(dtype) for k in FIELDS}
        eye = torch.eye(4, dtype=dtype).expand_as(p["g"]).clone()
        bd = Boundary(eye, p["g"], p["xi0"], p["xiT"], p["dxi0"], p["dxiT"])
        return bd, p["W"], self.c[idx].to(dtype), self.tau[idx].to(dtype)


def main(argv: list[str] | None = None) -> int:
    """Write the distillation targets of a dataset split (``refine="optimal"`` plans)."""
    from se3gym.generator import Generator
    from se3gym.generator.data_io import load_dataset
    from se3gym.generator.pretrained import pretrained_path

    p = argparse.ArgumentParser(prog="python -m se3gym.generator.distill", description=main.__doc__)
    p.add_argument("--data", required=True, type=Path, help="dataset folder (se3gym data)")
    p.add_argument("--split", default="train", choices=("train", "val", "test"))
    p.add_argument("--checkpoint", type=Path, default=None, help="generator (default: the shipped one)")
    p.add_argument("--out", required=True, type=Path, help="targets file to write (resumed if partial)")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--limit", type=int, default=0, help="only the first N problems (0: all)")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if args.threads < 1 or args.limit < 0:
        raise ValueError("--threads must be >= 1 and --limit >= 0")
    torch.set_num_threads(args.threads)
    path = Path(pretrained_path() if args.checkpoint is None else args.checkpoint)
    gen = Generator.load(path)
    ps = load_dataset(args.data, args.split)
    if args.limit:
        ps = ps[:args.limit]
    meta = {"generator_sha256": _sha(path), "data": str(args.data), "split": args.split, "n": len(ps),
            "refine": "optimal"}
    res = make_targets(gen, ps, args.out, batch=args.batch, meta=meta)
    err = res["pose_error"]
    print(f"wrote {args.out}: {res['n']} targets, refined pose error mean {float(err.mean()):.3g} max {float(err.max()):.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
