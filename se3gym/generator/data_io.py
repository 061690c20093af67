"""On-disk problem sets: one file per (metric family, motion phase, split), plus ``meta.json``.

Layout of a dataset folder::

    meta.json                 format, version, seed, n, sampling config, shard list with counts
                              and sha256 of each shard file
    {family}_{phase}_{split}.pt

Each ``.pt`` is ``torch.save`` of a plain dict ``{"header": {...}, "tensors": {...}}``: the header
(format, version, seed, shard seed, family, phase, split, count, config fingerprint) holds only
str/int/float, the tensors are those of :class:`se3gym.generator.data.ProblemSet` by field name.
Both load with ``torch.load(path, weights_only=True)``.

Determinism: each shard draws from its own generator seeded by ``shard_seed(seed, family, phase,
split)``, so a shard's content does not depend on which worker made it or on how many workers ran.
Writes are atomic (temporary file + ``os.replace``): an interrupted run leaves only finished shards
and hidden ``.*.tmp`` leftovers, and a rerun skips shards whose header matches and makes the rest.
"""
from __future__ import annotations

from se3gym._io import atomic_write

import hashlib
import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_all_start_methods, get_context
from pathlib import Path
from typing import Iterable, Sequence

import torch

from se3gym.generator.data import FAMILIES, PHASES, SPLITS, DataConfig, ProblemSet, sample_problems

FORMAT = "se3gym-problems"
VERSION = 1
DTYPES = {"float32": torch.float32, "float64": torch.float64}


def shard_name(family: str, phase: str, split: str) -> str:
    return f"{family}_{phase}_{split}.pt"


def shard_seed(seed: int, family: str, phase: str, split: str) -> int:
    """63-bit seed of one shard, a hash of the run seed and the shard's name."""
    h = hashlib.sha256(f"{FORMAT}/{seed}/{family}/{phase}/{split}".encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def split_counts(n: int, fractions: Sequence[float]) -> dict[str, int]:
    """Problems per split for ``n`` per (family, phase): train and val rounded, test the rest."""
    train = int(round(n * fractions[0]))
    val = min(int(round(n * fractions[1])), n - train)
    return {"train": train, "val": val, "test": n - train - val}


def config_fingerprint(cfg: DataConfig, dtype: str) -> str:
    text = json.dumps({"config": cfg.as_dict(), "dtype": dtype}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _header(seed: int, family: str, phase: str, split: str, count: int, fingerprint: str) -> dict:
    return {"format": FORMAT, "version": VERSION, "seed": int(seed),
            "shard_seed": shard_seed(seed, family, phase, split), "family": family, "phase": phase,
            "split": split, "count": int(count), "config": fingerprint}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_write(path: Path, write) -> None:
    """``write(file)`` into a hidden temporary file in the same folder, then ``os.replace``:
    readers and an interrupted run never see half a file at ``path``."""
    atomic_write(path, write)


def _read_shard(path: Path) -> dict:
    """Load one shard file; ``ValueError`` naming the file if it is unreadable or not a shard."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a truncated or foreign file
        raise ValueError(f"{path} is corrupt or not a torch file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(obj, dict) or not isinstance(obj.get("header"), dict) or not isinstance(obj.get("tensors"), dict):
        raise ValueError(f"{path} is not a problem shard (expected keys 'header' and 'tensors')")
    head = obj["header"]
    if head.get("format") != FORMAT or head.get("version") != VERSION:
        raise ValueError(f"{path} has format {head.get('format')!r} version {head.get('version')!r}; "
                         f"this se3gym reads {FORMAT!r} version {VERSION}: regenerate with 'se3gym data'")
    return obj


def make_shard(task: tuple) -> tuple[str, int]:
    """Sample and write one shard (runs in a worker process). Returns (file name, count)."""
    out_dir, seed, family, phase, split, count, cfg_dict, dtype_name = task
    torch.set_num_threads(1)
    cfg = DataConfig.from_dict(cfg_dict)
    gen = torch.Generator().manual_seed(shard_seed(seed, family, phase, split))
    ps = sample_problems(family, phase, count, cfg, gen, DTYPES[dtype_name])
    head = _header(seed, family, phase, split, count, config_fingerprint(cfg, dtype_name))
    tensors = {k: v.contiguous() for k, v in ps.tensors().items() if v is not None}
    path = Path(out_dir) / shard_name(family, phase, split)
    _atomic_write(path, lambda f: torch.save({"header": head, "tensors": tensors}, f))
    return path.name, count


def _shard_done(path: Path, expected: dict) -> bool:
    if not path.exists():
        return False
    try:
        return _read_shard(path)["header"] == expected
    except ValueError:
        return False


def write_dataset(out_dir: str | Path, n: int, seed: int = 0, cfg: DataConfig | None = None,
                  families: Iterable[str] = FAMILIES, phases: Iterable[str] = PHASES,
                  workers: int = 1, dtype: str = "float64", progress: bool = True) -> Path:
    """Generate a dataset folder (see the module docstring); resumes an interrupted run.

    Args:
        out_dir: target folder (created).
        n: problems per (family, phase), split by ``cfg.split_fractions``.
        seed: run seed; the files are a function of (seed, cfg, dtype, n) only.
        cfg: sampling ranges (default ``DataConfig()``).
        families, phases: which shards to make.
        workers: processes; 1 runs in this process.
        dtype: ``"float32"`` or ``"float64"``.
        progress: show a tqdm bar over problems.

    Returns:
        Path of the written ``meta.json``.
    """
    cfg = DataConfig() if cfg is None else cfg
    families, phases = list(families), list(phases)
    for f in families:
        if f not in FAMILIES:
            raise ValueError(f"unknown metric family {f!r}; expected some of {FAMILIES}")
    for p in phases:
        if p not in PHASES:
            raise ValueError(f"unknown motion phase {p!r}; expected some of {PHASES}")
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fp = config_fingerprint(cfg, dtype)
    counts = split_counts(n, cfg.split_fractions)
    plan = [(f, p, s, counts[s]) for f in families for p in phases for s in SPLITS]
    for name in [shard_name(f, p, s) for f, p, s, _ in plan] + ["meta.json"]:  # leftovers of an interrupted run
        for tmp in out.glob(f".{name}.*.tmp"):
            tmp.unlink()
    todo = [(str(out), seed, f, p, s, c, cfg.as_dict(), dtype) for f, p, s, c in plan
            if not _shard_done(out / shard_name(f, p, s), _header(seed, f, p, s, c, fp))]

    from tqdm.auto import tqdm

    bar = tqdm(total=sum(c for *_, c in plan), disable=not progress, unit="problem", desc="se3gym data")
    bar.update(sum(c for *_, c in plan) - sum(t[5] for t in todo))
    if workers == 1 or len(todo) <= 1:
        for task in todo:
            bar.update(make_shard(task)[1])
    else:
        # fork where the platform has it (workers inherit the imported modules, as torch's
        # DataLoader does; each worker sets one torch thread), else spawn
        ctx = get_context("fork" if "fork" in get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as pool:
            for fut in as_completed([pool.submit(make_shard, t) for t in todo]):
                bar.update(fut.result()[1])
    bar.close()

    shards = {}
    for f, p, s, c in plan:
        name = shard_name(f, p, s)
        shards[name] = {"family": f, "phase": p, "split": s, "count": c,
                        "shard_seed": shard_seed(seed, f, p, s), "sha256": _sha256(out / name)}
    meta = {"format": FORMAT, "version": VERSION, "seed": seed, "n": n, "dtype": dtype,
            "config": cfg.as_dict(), "config_fingerprint": fp, "families": families, "phases": phases,
            "splits": dict(zip(SPLITS, cfg.split_fractions)), "counts": counts, "shards": shards}
    meta_path = out / "meta.json"
    _atomic_write(meta_path, lambda f: f.write((json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()))
    return meta_path


def read_meta(data_dir: str | Path) -> dict:
    """``meta.json`` of a dataset folder, checked for format and version."""
    path = Path(data_dir) / "meta.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: not a dataset folder (make one with 'se3gym data')")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is corrupt: {exc}") from exc
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{path} has format {meta.get('format')!r} version {meta.get('version')!r}; "
                         f"this se3gym reads {FORMAT!r} version {VERSION}: regenerate with 'se3gym data'")
    return meta


def load_dataset(data_dir: str | Path, split: str, families: Iterable[str] | None = None,
                 phases: Iterable[str] | None = None, verify: bool = True) -> ProblemSet:
    """Load one split of a dataset folder as a single :class:`ProblemSet`.

    Args:
        data_dir: folder written by :func:`write_dataset`.
        split: ``"train"``, ``"val"`` or ``"test"``.
        families, phases: subsets to load (default: all the folder holds).
        verify: check each file's sha256 against ``meta.json``.

    Returns:
        The concatenated problems, in (family, phase) order.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    meta = read_meta(data_dir)
    families = meta["families"] if families is None else list(families)
    phases = meta["phases"] if phases is None else list(phases)
    sets = []
    for f in families:
        for p in phases:
            name = shard_name(f, p, split)
            entry = meta["shards"].get(name)
            if entry is None:
                raise ValueError(f"{data_dir} has no shard {name} (families {meta['families']}, phases {meta['phases']})")
            path = Path(data_dir) / name
            if not path.exists():
                raise FileNotFoundError(f"{path} is missing; rerun 'se3gym data' to complete the folder")
            if verify and _sha256(path) != entry["sha256"]:
                raise ValueError(f"{path} does not match its sha256 in meta.json (corrupt or replaced)")
            obj = _read_shard(path)
            try:
                sets.append(ProblemSet(**obj["tensors"]))
            except TypeError as exc:
                raise ValueError(f"{path} has unexpected fields: {exc}") from exc
    return ProblemSet.cat(sets)
