"""Arrays kept in files and mapped into the process, whose pages it hands back after each use.

The gap it fills: ``numpy.memmap`` maps a file, but every page read or written stays in the
process's resident set until the map is closed, so a sweep that passes over a large array
piece by piece ends up holding all of it. An out-of-core sweep wants a piece's pages
dropped from the process once the piece is done, the data kept in the file (and, while the
machine has memory to spare, in the page cache, from which the next pass faults them back
in without reading the disk). `Arena.empty` maps a fresh file shared (``MAP_SHARED``:
what is written goes to the file), and `Arena.release` drops the whole pages of an array
(or view) from the process with ``madvise(MADV_DONTNEED)``, which for a shared file mapping
keeps the data. The files are unlinked as soon as they are mapped: their space goes back
when the last array on them is freed, also if the process dies.

Only arrays on an arena's maps are ever released (anonymous memory given MADV_DONTNEED
would read back as zeros); `release` ignores any other array. Where the platform has no
``MADV_DONTNEED`` (not Linux or a BSD), `Arena.available` is False and callers keep their
arrays in memory.
"""

from __future__ import annotations

import math
import mmap
import os
import tempfile
import weakref
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import DTypeLike, NDArray

try:
    from numpy.lib.array_utils import byte_bounds
except ImportError:  # numpy < 2
    byte_bounds = np.byte_bounds  # noqa: NPY201

__all__ = ["Arena"]

_DONTNEED = getattr(mmap, "MADV_DONTNEED", None)
#: Each live map's start address (a release computes page offsets from it).
_STARTS: weakref.WeakKeyDictionary[mmap.mmap, int] = weakref.WeakKeyDictionary()


class Arena:
    """Arrays on unlinked files under ``directory`` (default: the temporary directory)."""

    def __init__(self, directory: str | os.PathLike[str] | None = None) -> None:
        if not self.available():
            raise OSError("Arena needs mmap.MADV_DONTNEED and shared file mappings.")
        self.directory = Path(directory if directory is not None else tempfile.gettempdir())

    @staticmethod
    def available() -> bool:
        """Whether this platform can drop a shared file mapping's pages (MADV_DONTNEED)."""
        return _DONTNEED is not None and hasattr(mmap, "MAP_SHARED")

    def empty(self, shape: int | tuple[int, ...], dtype: DTypeLike = np.float64) -> NDArray[Any]:
        """A zero-filled C-contiguous array on a file of its own (a plain empty array if it
        has no elements: a map cannot be empty)."""
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        dt = np.dtype(dtype)
        size = math.prod(shape)
        if size == 0:
            return np.zeros(shape, dtype=dt)
        fd, name = tempfile.mkstemp(prefix="tesseract-mb-paged-", dir=self.directory)
        try:
            os.ftruncate(fd, size * dt.itemsize)
            mm = mmap.mmap(fd, size * dt.itemsize, flags=mmap.MAP_SHARED)
        finally:
            os.close(fd)
            os.unlink(name)
        out = np.frombuffer(mm, dtype=dt, count=size).reshape(shape)
        _STARTS[mm] = out.ctypes.data
        return out

    def copy(self, a: NDArray[Any]) -> NDArray[Any]:
        """``a`` copied onto a file of its own, its pages released (C order)."""
        out = self.empty(a.shape, a.dtype)
        out[...] = a
        self.release(out)
        return out

    @staticmethod
    def holds(a: NDArray[Any]) -> bool:
        """Whether ``a`` (or the array it views) lies on an arena's map."""
        return _map_of(a) is not None

    @staticmethod
    def release(*arrays: NDArray[Any] | None) -> None:
        """Drop the whole pages of each array (or view) on an arena's map from the process;
        its data stay in the file. Other arrays (and None) are left alone."""
        for a in arrays:
            if a is None or a.size == 0:
                continue
            mm = _map_of(a)
            if mm is not None and mm in _STARTS:
                _drop(mm, _STARTS[mm], a)


def _drop(mm: mmap.mmap, start: int, a: NDArray[Any]) -> None:
    """MADV_DONTNEED on the whole pages of ``a`` inside ``mm`` (mapped at ``start``)."""
    lo, hi = byte_bounds(a)
    page = mmap.PAGESIZE
    first, last = -(-(lo - start) // page) * page, (hi - start) // page * page
    if last > first:
        mm.madvise(_DONTNEED, first, last - first)


def _map_of(a: NDArray[Any]) -> mmap.mmap | None:
    """The mmap under ``a``'s chain of bases, if any."""
    base: Any = a
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):
        base = base.obj
    return base if isinstance(base, mmap.mmap) else None
