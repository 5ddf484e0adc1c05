"""The heap trimmer (tesseract_mb._heap): freed heap memory handed back while a block runs."""

from __future__ import annotations

import ctypes
import threading
import time
from pathlib import Path

import pytest

from tesseract_mb import _heap

pytestmark = pytest.mark.skipif(
    not _heap.available() or not Path("/proc/self/status").exists(),
    reason="needs glibc's malloc_trim and /proc",
)


def _anon_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no RssAnon")


def _trimmers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "tesseract-mb-trim"]


def _freed_heap(libc: ctypes.CDLL, blocks: int = 1600, size: int = 64 * 1024) -> ctypes.c_void_p:
    """``blocks`` heap blocks written and freed, but for one allocated after them (so the
    free memory is not at the top of the heap, where malloc itself would give it back)."""
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    ptrs = [libc.malloc(size) for _ in range(blocks)]
    pin = libc.malloc(size)
    for p in ptrs:
        ctypes.memset(p, 1, size)
    for p in ptrs:
        libc.free(p)
    return pin


def test_trimming_hands_the_freed_heap_back_and_stops_with_its_blocks() -> None:
    libc = ctypes.CDLL(None)
    pin = _freed_heap(libc)
    try:
        held = _anon_mib()
        time.sleep(0.3)
        assert _anon_mib() > held - 20  # nobody trims: the 100 MiB freed stay resident
        assert _trimmers() == []
        with _heap.trimming(every=0.05) as on, _heap.trimming(every=0.05):
            assert on is True
            assert len(_trimmers()) == 1  # nested blocks share one thread
            deadline = time.monotonic() + 5
            while _anon_mib() > held - 60 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert _anon_mib() <= held - 60
        assert _trimmers() == []
    finally:
        libc.free(pin)


def test_overlapping_blocks_in_threads_share_one_trimmer_stopped_by_the_last() -> None:
    entered, leave = threading.Event(), threading.Event()

    def other() -> None:
        with _heap.trimming(every=0.05):
            entered.set()
            leave.wait(5)

    with _heap.trimming(every=0.05):
        worker = threading.Thread(target=other)
        worker.start()
        assert entered.wait(5)
    assert len(_trimmers()) == 1  # the first block ended, the other's keeps it running
    leave.set()
    worker.join(5)
    assert _trimmers() == []
