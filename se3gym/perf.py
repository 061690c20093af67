"""Process-level settings for fast CPU inference.

Batched planning allocates and frees many tensors of 0.1-10 MB per call. glibc's ``malloc`` serves
such blocks with fresh ``mmap`` pages and returns them to the OS on ``free`` (its dynamic thresholds
adapt only partly), so a call pays page faults on memory it has just released. The float64 pose
refinement feels it most (``assets/MODEL.md``, "Speed", gives the measured difference). PyTorch's CPU
performance guide makes the same point and suggests jemalloc or tcmalloc; this is the
dependency-free version.

The ``se3gym`` command calls :func:`tune_allocator` at start (``SE3GYM_TUNE_ALLOCATOR=0`` turns it
off); a library user calls it once in their own process if they want the same speed.

OpenMP: after each parallel operation torch's OpenMP workers spin for a while (GNU OpenMP's default
spin count), holding the other core. The compiled sweeps (:mod:`se3gym.trajectory._kernels`) that
follow a torch operation then share that core with a spinning thread (measured: a 512-problem
sweep right after a tensor conversion took 2.3 ms instead of 1.2 ms on two threads).
:func:`tune_openmp` shortens the spin (``GOMP_SPINCOUNT``); it must run before torch is imported,
so the ``se3gym`` command calls it first (``SE3GYM_TUNE_OPENMP=0`` turns it off) and a library user
sets ``GOMP_SPINCOUNT`` in their environment or calls it before ``import torch``.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import sys

M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
ENV = "SE3GYM_TUNE_ALLOCATOR"
ENV_OPENMP = "SE3GYM_TUNE_OPENMP"
SPIN_COUNT = 2000  # GOMP_SPINCOUNT: a few microseconds of spinning (GNU's default is 300000)

_applied: bool | None = None


def tune_allocator(mmap_threshold: int = 64 << 20, trim_threshold: int = 256 << 20) -> bool:
    """Let glibc keep freed blocks below ``mmap_threshold`` bytes in its heap and return free heap
    memory to the OS only above ``trim_threshold`` bytes (``mallopt``; at most that much stays
    reserved). Idempotent.

    Returns:
        True where applied (Linux with glibc), False elsewhere (nothing changed).
    """
    global _applied
    if _applied is not None:
        return _applied
    if min(mmap_threshold, trim_threshold) < 0:
        raise ValueError(f"thresholds must be >= 0 bytes, got {mmap_threshold} and {trim_threshold}")
    _applied = False
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        _applied = bool(libc.mallopt(M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(
            libc.mallopt(M_TRIM_THRESHOLD, int(trim_threshold)))
    return _applied


def tune_openmp(spin_count: int = SPIN_COUNT) -> bool:
    """Set ``GOMP_SPINCOUNT`` for torch's OpenMP runtime (module docstring). Takes effect only
    before torch is imported and where neither ``GOMP_SPINCOUNT`` nor ``OMP_WAIT_POLICY`` is set
    (the user's choice wins).

    Returns:
        True where it set the variable.
    """
    if not isinstance(spin_count, int) or spin_count < 0:
        raise ValueError(f"spin_count must be an int >= 0, got {spin_count!r}")
    if "torch" in sys.modules or "GOMP_SPINCOUNT" in os.environ or "OMP_WAIT_POLICY" in os.environ:
        return False
    os.environ["GOMP_SPINCOUNT"] = str(spin_count)
    return True


def _off(name: str) -> bool:
    return os.environ.get(name, "1").strip() in ("0", "false", "no", "off")


def tune_from_env() -> bool:
    """:func:`tune_openmp` unless ``SE3GYM_TUNE_OPENMP=0``, then :func:`tune_allocator` unless
    ``SE3GYM_TUNE_ALLOCATOR=0``; returns whether the allocator was tuned."""
    if not _off(ENV_OPENMP):
        tune_openmp()
    if _off(ENV):
        return False
    return tune_allocator()


def openmp_spin_count() -> str | None:
    """``GOMP_SPINCOUNT`` of this process's environment (None: the runtime's default)."""
    return os.environ.get("GOMP_SPINCOUNT")


def allocator_tuned() -> bool:
    """Whether :func:`tune_allocator` took effect in this process."""
    return bool(_applied)
