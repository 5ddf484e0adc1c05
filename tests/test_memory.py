"""release_memory and trimming hand the heap's freed pages back to the OS (glibc malloc_trim)."""

from __future__ import annotations

import ctypes
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tesseract_mb._memory import _malloc_trim, release_memory, trimming
from tesseract_mb._paged import Arena


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or _malloc_trim() is None, reason="glibc only"
)
def test_release_memory_returns_the_freed_heap() -> None:
    # Freeing a large (mmapped) array lifts glibc's mmap threshold above 1 MiB, so the
    # 1 MiB arrays below come from the heap; every other one is kept, so the freed ones are
    # holes that cannot merge into the heap's top: their pages stay resident until trimmed.
    big = np.ones(2**21)  # 16 MiB (glibc lifts the threshold up to 32 MiB only)
    del big
    arrays = [np.ones(2**17) for _ in range(300)]  # 300 x 1 MiB, touched
    keep = arrays[1::2]
    del arrays
    before = _rss()
    assert release_memory()
    freed = before - _rss()
    assert freed > 100 * 2**20, f"only {freed / 2**20:.0f} of 150 MiB freed returned"
    assert all(a.sum() == 2**17 for a in keep)  # the live arrays are untouched


def test_release_memory_is_harmless_without_glibc(monkeypatch: pytest.MonkeyPatch) -> None:
    from tesseract_mb import _memory

    monkeypatch.setattr(_memory, "_malloc_trim", lambda: None)
    assert release_memory() is False


@pytest.mark.skipif(not Arena.available(), reason="needs MADV_DONTNEED")
def test_an_arena_array_hands_its_pages_back_and_keeps_its_data(tmp_path) -> None:
    """Arena.release drops a mapped array's pages from the resident set; reading it again
    gives the same data (the file keeps them); other arrays are never touched."""
    arena = Arena(tmp_path)
    a = arena.empty((2**21,))  # 16 MiB
    a[:] = np.arange(a.size, dtype=float)
    assert list(tmp_path.iterdir()) == []  # unlinked once mapped
    assert Arena.holds(a)
    assert Arena.holds(a[10:20])
    before = _rss()
    Arena.release(a)
    assert before - _rss() > 12 * 2**20  # (partial pages at the ends stay)
    np.testing.assert_array_equal(a[::4096], np.arange(0, a.size, 4096, dtype=float))
    Arena.release(a[: a.size // 2])  # a view: its whole pages only
    assert a[a.size // 2 - 1] == a.size // 2 - 1
    plain = np.ones(2**20)
    assert not Arena.holds(plain)
    Arena.release(plain, None)  # not an arena's: left alone (not zeroed)
    assert plain.min() == 1.0
    copied = arena.copy(np.arange(12.0).reshape(3, 4))
    assert Arena.holds(copied)
    np.testing.assert_array_equal(copied, np.arange(12.0).reshape(3, 4))
    assert arena.empty((0, 3)).shape == (0, 3)  # no map for no elements


_TRIMS = pytest.mark.skipif(
    _malloc_trim() is None or not os.path.exists("/proc/self/status"),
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


@_TRIMS
def test_trimming_hands_the_freed_heap_back_and_stops_with_its_blocks() -> None:
    libc = ctypes.CDLL(None)
    pin = _freed_heap(libc)
    try:
        held = _anon_mib()
        time.sleep(0.3)
        assert _anon_mib() > held - 20  # nobody trims: the 100 MiB freed stay resident
        assert _trimmers() == []
        with trimming(every=0.05) as on, trimming(every=0.05):
            assert on is True
            assert len(_trimmers()) == 1  # nested blocks share one thread
            deadline = time.monotonic() + 5
            while _anon_mib() > held - 60 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert _anon_mib() <= held - 60
        assert _trimmers() == []
    finally:
        libc.free(pin)


@_TRIMS
def test_overlapping_blocks_in_threads_share_one_trimmer_stopped_by_the_last() -> None:
    entered, leave = threading.Event(), threading.Event()

    def other() -> None:
        with trimming(every=0.05):
            entered.set()
            leave.wait(5)

    with trimming(every=0.05):
        worker = threading.Thread(target=other)
        worker.start()
        assert entered.wait(5)
    assert len(_trimmers()) == 1  # the first block ended, the other's keeps it running
    leave.set()
    worker.join(5)
    assert _trimmers() == []
