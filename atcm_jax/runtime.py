"""Process-level helpers of the engines (no simulation here).

`release_freed_memory`: after XLA compiles a program, the memory its compiler freed stays in
the C heap (glibc keeps freed pages for reuse), and the arrays of the run that follows are
allocated elsewhere, so the process's peak resident memory is the compiler's retained heap
*plus* the run's. Returning the freed pages once after compiling makes the peak the larger of
the two instead (1024 episodes on a 1.7 M-cell map at 0.03 m: 2037-2120 -> 1487-1557 MiB
peak, `benchmarks/map_memory.py`, docs/performance.md).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_freed_memory"]


@functools.lru_cache(maxsize=1)
def _trim():
    """glibc's ``malloc_trim`` (None where the C library has none: macOS, musl)."""
    name = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None


def release_freed_memory() -> bool:
    """Give the C heap's free pages back to the operating system (``malloc_trim(0)``);
    whether that was possible. Cheap (milliseconds); changes no result."""
    trim = _trim()
    if trim is None:
        return False
    trim(0)
    return True
