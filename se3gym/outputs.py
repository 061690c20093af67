"""Where commands write, and the guard that keeps shipped artifacts and committed results intact.

Every command writes under ``runs/`` (relative to the working folder) unless told otherwise.
``assets/`` (the shipped models, configs and cards) and ``docs/results/`` (the committed result
files) are *protected*: a command writes there only when given such a path explicitly, and replaces
a file that already exists there only with ``--force``. Output paths are checked before the work
starts (:func:`check_file`, :func:`check_dir`), so a long run never ends in an unwritable path or a
refused overwrite; each command prints every file it wrote (:func:`wrote`).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

__all__ = ["OutputError", "RUNS", "check_dir", "check_file", "is_protected", "protected_roots", "wrote"]

#: Root of every command's default outputs (relative to the working folder).
RUNS = Path("runs")


class OutputError(ValueError):
    """An output path that cannot or may not be written (the command line exits with status 2)."""


def protected_roots() -> list[Path]:
    """The folders whose files are never replaced without ``--force``: the shipped assets folder
    (``se3gym.paths.ASSETS``), the checkout's ``docs/results/`` beside it, and ``assets/`` and
    ``docs/results/`` of the working folder."""
    from se3gym import paths

    cwd = Path.cwd()
    roots = [paths.ASSETS, paths.ASSETS.parent / "docs" / "results", cwd / "assets", cwd / "docs" / "results"]
    out: list[Path] = []
    for r in roots:
        r = r.resolve()
        if r not in out:
            out.append(r)
    return out


def is_protected(path: str | Path) -> bool:
    """Whether ``path`` lies in (or is) one of :func:`protected_roots`."""
    p = Path(path).resolve()
    return any(p == r or r in p.parents for r in protected_roots())


def _check_writable_parent(p: Path, what: str) -> None:
    """The nearest existing ancestor of ``p`` must be a writable folder (the rest is created)."""
    anc = p.parent
    while not anc.exists():
        if anc.parent == anc:
            break
        anc = anc.parent
    if not anc.is_dir():
        raise OutputError(f"{what} {p}: cannot be created, {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: cannot be written, folder {anc} is not writable")


def check_file(path: str | Path, *, force: bool = False, what: str = "output file") -> Path:
    """Check before the work that ``path`` can be written and may be replaced.

    Raises :class:`OutputError` naming the path when it is a folder, when its folder cannot be
    created or written, or when it is an existing file under a protected folder and ``force`` is
    not set. Returns the path.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{what} {p} is a folder; give a file path")
    _check_writable_parent(p, what)
    if p.exists() and not force and is_protected(p):
        raise OutputError(f"{what} {p} would replace a shipped or committed file (assets/ and docs/results/ "
                          "are protected); write elsewhere, or pass --force to replace it")
    return p


def check_dir(path: str | Path, *, stems: Iterable[str] = (), force: bool = False,
              what: str = "output folder") -> Path:
    """Check before the work that folder ``path`` can be created and written.

    Under a protected folder, files named ``STEM.*`` or ``STEM_*`` for any of ``stems`` (what the
    command writes there; every file if ``stems`` is empty) must not exist unless ``force`` is set.
    Raises :class:`OutputError` naming the path and the files; returns the path.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p} is a file, not a folder")
    _check_writable_parent(p / "x", what)
    if p.is_dir() and not force and is_protected(p):
        stems = list(stems)
        hits = sorted(q.name for q in p.iterdir() if q.is_file()
                      and (not stems or any(q.name.startswith((f"{s}.", f"{s}_")) for s in stems)))
        if hits:
            shown = ", ".join(hits[:6]) + (f" and {len(hits) - 6} more" if len(hits) > 6 else "")
            raise OutputError(f"{what} {p} is protected and already holds {shown}; write elsewhere "
                              "(the default is under runs/), or pass --force to replace them")
    return p


def wrote(*paths: str | Path | None) -> None:
    """Print ``wrote PATH`` for every written file (None entries are skipped)."""
    for p in paths:
        if p is not None:
            print(f"wrote {p}", flush=True)
