"""Run SciPy's dense kernels single-threaded while a solver works.

The solvers' SciPy calls (SLSQP's quadratic subproblems, ``solve_bvp``'s sparse-LU and dense
blocks) are small; OpenBLAS threads add only contention, and on a loaded two-core machine they
made SLSQP iterations 10-50x slower (measured: 4.6 ms vs 50 ms per iteration, 55 variables and
200 constraints). :func:`blas_threads` sets the thread count of every loaded OpenBLAS for the
duration of a ``with`` block and restores it after: through ``threadpoolctl`` when it is
installed, else through OpenBLAS's own ``*_set_num_threads`` entry points found in the shared
libraries this process has loaded (Linux); elsewhere it does nothing.
"""
from __future__ import annotations

import ctypes
from contextlib import contextmanager
from functools import lru_cache

# (getter, setter) symbol names exported by the OpenBLAS builds NumPy and SciPy ship
_SYMBOLS = (
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
    ("openblas_get_num_threads", "openblas_set_num_threads"),
)


@lru_cache(maxsize=1)
def _openblas() -> tuple:
    """(get, set) function pairs of the OpenBLAS libraries mapped into this process."""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        return ()
    pairs = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in _SYMBOLS:
            if hasattr(lib, get_name) and hasattr(lib, set_name):
                get, set_ = getattr(lib, get_name), getattr(lib, set_name)
                get.restype, set_.argtypes = ctypes.c_int, [ctypes.c_int]
                pairs.append((get, set_))
                break
    return tuple(pairs)


@contextmanager
def blas_threads(n: int = 1):
    """Limit OpenBLAS to ``n`` threads inside the block (restored on exit)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(n, user_api="blas"):
            yield
        return
    import scipy.linalg  # noqa: F401  (make sure SciPy's OpenBLAS is loaded before the scan)

    pairs = _openblas()
    old = [get() for get, _ in pairs]
    for _, set_ in pairs:
        set_(n)
    try:
        yield
    finally:
        for (_, set_), k in zip(pairs, old):
            set_(k)
