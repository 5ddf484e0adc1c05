"""Executing the runs of a sweep: in the calling process or on Dask, each failure named.

The `RunFn` contract, the `_Task` record of one run (configuration, replicate, seed), the
two executors and the Dask client (a ``LocalCluster`` of single-threaded workers, or an
existing scheduler behind a bounded handshake). Used by `tesseract_mb.sweep` only.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .exceptions import SweepRunError

if TYPE_CHECKING:
    from dask.distributed import Client

__all__ = ["RunFn"]

RunFn = Callable[[dict[str, Any], int], dict[str, Any]]
"""A run: ``fn(config, seed) -> {field: value}``, a top-level (picklable) function."""

# Dask runs one task per single-threaded worker process; a multi-threaded BLAS in each of them
# would oversubscribe the cores.
_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class _Task:
    index: int  # position of the configuration in the grid
    replicate: int
    seed: int
    config: dict[str, Any]
    fields: list[str]  # the configuration's CSV fields, in column order

    def describe(self) -> str:
        return (
            f"configs[{self.index}] = {self.config!r}, replicate {self.replicate} "
            f"(seed {self.seed})"
        )


# ---------------------------------------------------------------------- executing runs
def _run_in_process(fn: RunFn, tasks: list[_Task]) -> Iterator[tuple[_Task, Any]]:
    for task in tasks:
        try:
            result = fn(dict(task.config), task.seed)
        except Exception as exc:
            raise _run_error(task, exc) from exc
        yield task, result


def _run_on_dask(client: Client, fn: RunFn, tasks: list[_Task]) -> Iterator[tuple[_Task, Any]]:
    from dask.distributed import as_completed

    futures = {client.submit(fn, dict(t.config), t.seed, pure=False): t for t in tasks}
    for future in as_completed(futures):  # type: ignore[no-untyped-call]
        task = futures.pop(future)
        try:
            result = future.result()
        except Exception as exc:
            raise _run_error(task, exc) from exc
        future.release()
        yield task, result


def _run_error(task: _Task, exc: Exception) -> SweepRunError:
    return SweepRunError(
        f"The run of {task.describe()} raised {type(exc).__name__}: {exc}",
        task.config,
        task.replicate,
        task.seed,
    )


@contextlib.contextmanager
def _environ(values: Mapping[str, str]) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, old in saved.items():
            if old is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = old


#: Seconds allowed to connect to an existing scheduler.
_CONNECT_TIMEOUT = 20


def _connect(client_type: Any, scheduler: str) -> Any:
    """``Client(scheduler)`` with a bounded handshake.

    An address that accepts connections but is not a Dask scheduler must fail with a clear
    error, not hang (``Client``'s own timeout covers the TCP connection, not the handshake)
    or crash while deserialising a foreign reply. The attempt runs in a daemon thread so a
    stuck handshake cannot keep the process alive.
    """
    box: dict[str, Any] = {}

    def attempt() -> None:
        try:
            box["client"] = client_type(scheduler, timeout=_CONNECT_TIMEOUT)
        except BaseException as exc:  # noqa: BLE001 - reported below, whatever it is
            box["error"] = exc

    thread = threading.Thread(target=attempt, daemon=True, name="dask-connect")
    thread.start()
    thread.join(_CONNECT_TIMEOUT + 5)
    if "client" in box:
        return box["client"]
    why = box.get("error")
    detail = (
        f"{type(why).__name__}: {why}" if why is not None else f"no answer in {_CONNECT_TIMEOUT} s"
    )
    raise OSError(
        f"Could not connect to the Dask scheduler at {scheduler!r} (is it a Dask scheduler?): "
        f"{detail}"
    )


@contextlib.contextmanager
def _dask_client(scheduler: str | None, workers: int) -> Iterator[Client]:
    # Imported here: dask.distributed takes a while to import and in-process sweeps skip it.
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        client = _connect(Client, scheduler)
        try:
            yield client
        finally:
            client.close()
        return
    # The worker processes are spawned while the variables are set (so they hold before the
    # workers import numpy) and get them again from the nanny's env on a restart.
    with _environ(_WORKER_ENV):
        cluster = LocalCluster(  # type: ignore[no-untyped-call]
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
            env=dict(_WORKER_ENV),
            # The scheduler serves HTTP routes even without a dashboard, by default on port
            # 8787, and warns when another cluster has it: a free local port instead.
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
        )
    try:
        client = Client(cluster)  # type: ignore[no-untyped-call]
        try:
            yield client
        finally:
            client.close()  # type: ignore[no-untyped-call]
    finally:
        cluster.close()
