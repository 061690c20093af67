"""Process-level settings for fast CPU inference.

Batched planning allocates and frees many tensors of 0.1-10 MB per call. glibc's ``malloc`` serves
such blocks with fresh ``mmap`` pages and returns them to the OS on ``free`` (its dynamic thresholds
adapt only partly), so a call pays page faults on memory it has just released. The float64 pose
refinement feels it most (``assets/MODEL.md``, "Speed", gives the measured difference). PyTorch's CPU
performance guide makes the same point and suggests jemalloc or tcmalloc; this is the
dependency-free version.

The ``se3gym`` command calls :func:`tune_allocator` at start (``SE3GYM_TUNE_ALLOCATOR=0`` turns it
off); a library user calls it once in their own process if they want the same speed.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
ENV = "SE3GYM_TUNE_ALLOCATOR"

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


def tune_from_env() -> bool:
    """:func:`tune_allocator` unless the environment sets ``SE3GYM_TUNE_ALLOCATOR=0``."""
    if os.environ.get(ENV, "1").strip() in ("0", "false", "no", "off"):
        return False
    return tune_allocator()


def allocator_tuned() -> bool:
    """Whether :func:`tune_allocator` took effect in this process."""
    return bool(_applied)
