"""Freed heap memory handed back to the system while a long job runs (glibc's malloc).

glibc keeps the memory a process frees inside its malloc arenas, for the next
allocations, and returns to the system only a free stretch at the top of the main heap.
A fit's threads each allocate and free many temporaries of a piece's size (one arena per
thread), and the arenas' free space left between blocks still in use grows with the
problems: a streamed fit of a 2 x 10^7-row log held about 200 MiB of freed memory
resident during its fits (one trace of ``fit --method als``; with `trimming` the fits'
anonymous memory stayed between 230 and 310 MiB, against 450 to 480 without).
`trimming` calls ``malloc_trim(0)``, which gives back every whole free page of every
arena (glibc >= 2.8), every `EVERY` seconds from a daemon thread while its block runs.
Where the C library has no ``malloc_trim`` (musl, macOS, Windows) it does nothing.

The gap it fills: neither numpy nor the standard library can ask the allocator to give
back free memory.
"""

from __future__ import annotations

import contextlib
import ctypes
import threading
from collections.abc import Callable, Iterator

__all__ = ["EVERY", "available", "trimming"]

#: Seconds between two trims. Each one costs a walk of the arenas' free lists (about a
#: millisecond); what it gives back is faulted in again when reused, so a shorter period
#: trades time for a lower resident set.
EVERY = 1.0


def _malloc_trim() -> Callable[[int], int] | None:
    try:
        return ctypes.CDLL(None).malloc_trim  # type: ignore[no-any-return]  # the process's C library
    except (OSError, AttributeError, TypeError):  # no such symbol, or no C library to load
        return None


_TRIM = _malloc_trim()
_LOCK = threading.Lock()
_USERS = 0
_THREAD: tuple[threading.Thread, threading.Event] | None = None


def available() -> bool:
    """Whether this process's C library can give back free heap memory (glibc)."""
    return _TRIM is not None


@contextlib.contextmanager
def trimming(every: float = EVERY) -> Iterator[bool]:
    """Within the block, the free heap memory is given back every ``every`` seconds (and
    once more when the block ends); blocks open at once (nested, or in several threads)
    share one thread, started by the first and stopped by the last. Yields whether it is
    (False where the C library cannot: nothing changes)."""
    global _USERS, _THREAD
    if _TRIM is None:
        yield False
        return
    with _LOCK:
        _USERS += 1
        if _THREAD is None:
            stop = threading.Event()
            thread = threading.Thread(
                target=_run, args=(stop, every), name="tesseract-mb-trim", daemon=True
            )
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
        _TRIM(0)


def _run(stop: threading.Event, every: float) -> None:
    assert _TRIM is not None
    while not stop.wait(every):
        _TRIM(0)
