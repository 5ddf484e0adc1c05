"""Freed memory handed back to the operating system between the phases of a large fit,
and while its fits run.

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

The fits need it too, and not only between phases: each of a fit's threads allocates and
frees many temporaries of a piece's size from an arena of its own, and the free space
left between blocks still in use grows with the problems. A resident-set trace of a
streamed fit of the 2 x 10^7-row log (``fit --method als``) held 450 to 480 MiB of
anonymous memory during its fits, 230 to 310 MiB with ``malloc_trim(0)`` called every
half second from another thread. `trimming` does that, every `EVERY` seconds, while its
block runs (`fit` and `tesseract_mb.estimators.als.paged_fits` use it).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import sys
import threading
from collections.abc import Iterator

__all__ = ["EVERY", "release_memory", "trimming"]

#: Seconds between two trims of `trimming`. Each costs a walk of the arenas' free lists
#: (about a millisecond); what it gives back is faulted in again when reused, so a shorter
#: period trades time for a lower resident set.
EVERY = 1.0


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


_LOCK = threading.Lock()
_USERS = 0
_THREAD: tuple[threading.Thread, threading.Event] | None = None


@contextlib.contextmanager
def trimming(every: float | None = None) -> Iterator[bool]:
    """Within the block, the allocator's free pages are handed back every ``every``
    seconds (default `EVERY`; glibc ``malloc_trim(0)`` from a daemon thread) and once more
    when it ends; blocks open at once (nested, or in several threads) share one thread,
    started by the first and stopped by the last. Yields whether it trims (False where the
    C library cannot: nothing changes)."""
    global _USERS, _THREAD
    trim = _malloc_trim()
    if trim is None:
        yield False
        return
    with _LOCK:
        _USERS += 1
        if _THREAD is None:
            stop = threading.Event()
            period = EVERY if every is None else float(every)
            thread = threading.Thread(
                target=_trim_every, args=(trim, stop, period), name="tesseract-mb-trim",
                daemon=True,
            )  # fmt: skip
            thread.start()
            _THREAD = (thread, stop)
    try:
        yield True
    finally:
        with _LOCK:
            _USERS -= 1
            ending, _THREAD = (_THREAD, None) if _USERS == 0 else (None, _THREAD)
        if ending is not None:
            ending[1].set()
            ending[0].join()
        trim(0)


def _trim_every(trim: ctypes._CFuncPtr, stop: threading.Event, every: float) -> None:  # type: ignore[name-defined]
    while not stop.wait(every):
        trim(0)
