"""Independent fits on threads, with the package's warnings kept in order and on the caller.

The per-state fits of `estimate_model` are independent (each has its own random stream)
and spend their time in numpy kernels that release the GIL, so threads run them side by
side on the cores of one machine (no pickling, no extra memory for the data). Python's
``warnings`` machinery is process-global and walks the warning thread's stack: a warning
raised on a worker would point at ``concurrent.futures`` instead of the user's line, come in
whatever order the threads ran, and a ``warnings.catch_warnings`` on one worker would race
with the others. So the package warns through `warn` and silences through `suppress`: on a
worker both act on the task's own record, which `thread_map` re-emits on the calling thread
in the order of the tasks once they are done, exactly as a sequential run would have.
`collect` keeps them instead, for a caller that reports them in its own results. The
standard library's ``concurrent.futures`` has no such hook; this module is that gap.
"""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from ._validation import user_stacklevel

__all__ = ["available_cores", "collect", "suppress", "thread_map", "warn"]

T = TypeVar("T")
R = TypeVar("R")

_local = threading.local()


def _suppressed() -> tuple[type[Warning], ...]:
    return getattr(_local, "suppressed", ())


def warn(message: str, category: type[Warning]) -> None:
    """``warnings.warn(message, category)`` pointing at the user's line; on a `thread_map`
    worker, recorded for the calling thread instead. Categories under `suppress` are dropped.
    """
    if issubclass(category, _suppressed()):
        return
    for wanted, caught in reversed(getattr(_local, "collectors", ())):
        if issubclass(category, wanted):
            caught.append(message)
            return
    record = getattr(_local, "record", None)
    if record is not None:
        record.append((message, category))
        return
    warnings.warn(message, category, stacklevel=user_stacklevel())


@contextlib.contextmanager
def suppress(*categories: type[Warning]) -> Iterator[None]:
    """Drop the package's own warnings of ``categories`` (and subclasses) raised through
    `warn` in this block, on this thread and on the `thread_map` workers it starts."""
    before = _suppressed()
    _local.suppressed = before + categories
    try:
        yield
    finally:
        _local.suppressed = before


@contextlib.contextmanager
def collect(*categories: type[Warning]) -> Iterator[list[str]]:
    """Keep the messages of the package's own warnings of ``categories`` raised in this
    block (through `warn`, on this thread or on the `thread_map` workers it starts) in the
    list yielded, instead of showing them: for a caller that reports them in its results.
    """
    caught: list[str] = []
    before = getattr(_local, "collectors", ())
    _local.collectors = (*before, (categories, caught))
    try:
        yield caught
    finally:
        _local.collectors = before


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the platform has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform (macOS, Windows)
        return os.cpu_count() or 1


def thread_map(
    func: Callable[[T], R],
    items: Sequence[T],
    n_jobs: int,
    *,
    costs: Sequence[float] | None = None,
) -> list[R]:
    """``[func(x) for x in items]`` on up to ``n_jobs`` threads, with the same results and
    warnings (in the same order) as that list comprehension.

    ``func`` must not share mutable state across items. ``costs`` (one per item, e.g. its
    data size) starts the costliest first, which shortens the run when the items' times
    differ (longest processing time first). The first exception, in item order, is raised
    once every started task has ended.
    """
    if n_jobs <= 1 or len(items) <= 1:
        return [func(x) for x in items]
    suppressed = _suppressed()

    def task(x: T) -> tuple[R | None, BaseException | None, list[tuple[str, type[Warning]]]]:
        record: list[tuple[str, type[Warning]]] = []
        _local.record, _local.suppressed = record, suppressed
        try:
            return func(x), None, record
        except BaseException as exc:  # raised on the calling thread, after its warnings
            return None, exc, record
        finally:
            del _local.record
            _local.suppressed = ()

    order = range(len(items))
    if costs is not None:
        order = sorted(order, key=lambda i: -costs[i])  # stable: ties keep item order
    with ThreadPoolExecutor(max_workers=min(n_jobs, len(items))) as pool:
        futures = {i: pool.submit(task, items[i]) for i in order}
    done = [futures[i].result() for i in range(len(items))]
    results = []
    for result, exc, record in done:
        for message, category in record:
            warn(message, category)
        if exc is not None:
            raise exc
        results.append(result)
    return results  # type: ignore[return-value]  # no exception: every result is an R
