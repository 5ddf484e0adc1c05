"""Freed memory handed back to the operating system between the phases of a large fit.

glibc's allocator serves arrays below its mmap threshold (which rises to 32 MiB as large
arrays are freed) from its heap, and keeps what is freed there: after the grouping pass of
a large log, whose merges allocate and free many per-state arrays of a few MiB, the heap
holds far more than the groupings left alive (measured on the 10^7-row log of
``benchmarks/bench_fit_scale.py``, ``--chunk-rows 200000``: 1301 MiB resident after the
pass, 863 MiB after ``malloc_trim(0)``, 775 MiB once pyarrow's pool released its unused
pages too; the groupings are 623 MB). The fits that follow would stack their own arrays on
top. `release_memory` trims both at a phase boundary; Dask's worker memory guide
recommends the same call for the same reason. Trimming inside the pass is not worth it:
after every merge it kept the peak 5 % lower and cost 50 % more time (pages faulted in
again). Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import functools
import sys

__all__ = ["release_memory"]


@functools.cache
def _malloc_trim() -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    if not sys.platform.startswith("linux"):
        return None
    try:
        trim = ctypes.CDLL(None).malloc_trim  # the process's own symbols: its libc's
    except (OSError, AttributeError):  # not glibc (e.g. musl): nothing to trim
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim  # type: ignore[no-any-return]


def release_memory() -> bool:
    """Hand the allocator's free pages back to the OS (glibc ``malloc_trim(0)``) and
    pyarrow's pool's unused memory, if pyarrow is loaded. Returns whether malloc_trim ran
    (with another allocator preloaded, e.g. jemalloc, it runs but has nothing to trim).
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
    arrow = sys.modules.get("pyarrow")
    if arrow is not None:
        arrow.default_memory_pool().release_unused()
    return trim is not None
