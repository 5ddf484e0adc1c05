"""``fit``'s data: a log read whole, streamed from Parquet in chunks, or grouped on Dask.

A grouped method (``Estimator.grouped``) fits from the per-(s, u) sums of the log, so a
Parquet log is streamed (`tesseract_mb.chunks`, `tesseract_mb.estimators.streaming`) and a
log read whole is grouped as one chunk: the same split, the same sums, the same model. The
others need the samples and read the log whole.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from .._memory import release_memory
from ..chunks import chunk_rows_for, expand_paths, open_parquet
from ..estimators.observations import Observations, merge_taking
from ..estimators.registry import ESTIMATORS, get_estimator
from ..estimators.stored import Spiller, merge_spilled
from ..estimators.streaming import (
    GroupedSplit,
    group_split,
    group_split_dask,
    holdout_mask,
    split_key,
)
from ..logs import transition_format
from ..sampling import Dataset
from ._shared import _describe_data, _progress, _read_data

STREAM_OPTIONS = ("--chunk-rows", "--scheduler", "--workers")
#: Seconds to wait for the scheduler of --scheduler to answer.
SCHEDULER_TIMEOUT = 30.0


@dataclass
class FitData:
    """What ``fit`` fits and scores on: the training and held-out parts, then all of it.

    `take_whole` returns the whole log (the refit's input) and drops the parts; a grouped
    log's parts are then let go state by state while their merge is built
    (`merge_taking`), so they and the merge are not all held at once.
    """

    describe: str
    summary: dict[str, Any]
    train: Dataset | Observations
    test: Dataset | Observations
    n_samples: int
    merge: Callable[[], Dataset | Observations] = field(repr=False)
    #: The temporary directory of a streamed log's stored groupings (removed with it).
    store: tempfile.TemporaryDirectory[str] | None = field(default=None, repr=False)

    def close(self) -> None:
        """Remove the files of a streamed log's stored groupings (nothing otherwise)."""
        if self.store is not None:
            self.store.cleanup()

    def take_whole(self) -> Dataset | Observations:
        """All of the log (computed on first call); the parts are released."""
        # The merge holds the only other references to the parts (and lets them go).
        self.train = self.test = None  # type: ignore[assignment]
        whole = self.merge()
        release_memory()  # the parts' and the held-out fits' freed arrays, before the refit
        self.merge = lambda: whole
        self.train = self.test = whole
        return whole


def _grouped(method: str, options: dict[str, Any]) -> bool:
    """Whether ``method`` (with its options) fits from the grouped sums."""
    return get_estimator(method).grouped and options.get("structure", "per-state") == "per-state"


def _streaming_asked(args: argparse.Namespace) -> list[str]:
    asked = [args.chunk_rows, args.scheduler, args.workers]
    return [name for name, v in zip(STREAM_OPTIONS, asked, strict=True) if v is not None]


def load_fit_data(args: argparse.Namespace, method: str, options: dict[str, Any]) -> FitData:
    """The log of ``--data``, split by the per-row hash of ``--seed`` (``--holdout``)."""
    paths = expand_paths(args.data)
    parquet = all(transition_format(p) == "parquet" for p in paths)
    asked = _streaming_asked(args)
    grouped = _grouped(method, options)
    if args.scheduler is not None and args.workers is not None:
        raise ValueError("Give --scheduler (an existing Dask cluster) or --workers (a local "
                         "one), not both.")  # fmt: skip
    # The importance-weighted sums are grouped only for a method that uses them (rtpm):
    # for the others they would be 2 + |S| of the 4 + |S| float sums per (s, u) pair.
    ipw = get_estimator(method).needs_behaviour_prob
    if parquet and grouped:
        return _streamed(args, paths, ipw)
    if asked:
        can = ", ".join(n for n, e in ESTIMATORS.items() if e.grouped)
        why = (
            f"--method {method} needs the samples in memory"
            if not grouped
            else "the data are not Parquet"
        )
        raise ValueError(
            f"{'/'.join(asked)} stream Parquet logs for the methods that fit from grouped "
            f"sums ({can}; als with --fit-structure per-state); {why}. Leave "
            f"{'/'.join(asked)} out to read the log whole."
        )
    if len(paths) > 1:
        raise ValueError(
            f"--data {str(args.data)!r} names {len(paths)} files; several files are read as "
            "one log only as Parquet, streamed (a grouped method)."
        )
    data = _read_data(args)
    test_mask = holdout_mask(np.arange(data.n_samples), args.holdout, split_key(args.seed))
    _check_split(int(test_mask.sum()), data.n_samples, args.holdout)
    summary = _summary(data.n_samples, data.n_states, data.action_shape, data.has_behaviour_prob)
    describe, n = _describe_data(data, args.data), data.n_samples
    if grouped:
        split = group_split([(0, data)], args.holdout, split_key(args.seed), ipw=ipw)
        del data  # the log read whole is not kept: its grouping is
        release_memory()
        merge = _merger(split.train, split.test)
        return FitData(describe, summary, split.train, split.test, n, merge)
    parts = (data.subset(~test_mask), data.subset(test_mask))
    return FitData(describe, summary, *parts, n, lambda: data)


def _check_split(n_test: int, n: int, fraction: float) -> None:
    if n_test < 1 or n_test >= n:
        raise ValueError(
            f"--holdout {fraction:g} holds out {n_test} of {n} transitions; both the training "
            "and the held-out part need at least one (raise or lower --holdout)."
        )


def _summary(n: int, ns: int, shape: Any, has_prob: bool) -> dict[str, Any]:
    return {
        "n_samples": int(n),
        "n_states": int(ns),
        "action_counts": [int(u) for u in shape],
        "has_behaviour_prob": bool(has_prob),
    }


def _streamed(args: argparse.Namespace, paths: tuple[Any, ...], ipw: bool) -> FitData:
    """A Parquet log grouped a chunk at a time, here or on Dask."""
    n_actions = args.n_actions
    if n_actions is not None and len(n_actions) == 1:
        n_actions = n_actions[0]
    start = time.perf_counter()
    src = open_parquet(
        paths, columns=args.columns, n_states=args.n_states, n_actions=n_actions,
        chunk_rows=args.chunk_rows,
    )  # fmt: skip
    rows = args.chunk_rows or chunk_rows_for(src.n_columns)
    # The groupings go to files (estimators.stored): the pass keeps its small parts and one
    # state's merge in memory, and each fit reads the states it is fitting (as many as
    # --jobs), not every state's sums. Removed when fit ends (FitData.close), or here.
    store = tempfile.TemporaryDirectory(prefix="tesseract-mb-fit-", ignore_cleanup_errors=True)
    try:
        spiller = Spiller(Path(store.name), store)
        split, how = _group_pass(args, src, rows, ipw, spiller)
        n_chunks, train, test = split.n_chunks, split.train, split.test
        del split
        _check_split(test.n_samples, src.n_rows, args.holdout)
    except BaseException:
        store.cleanup()
        raise
    release_memory()  # what the pass's merges freed, before the fits (see _memory)
    seconds = time.perf_counter() - start
    n = src.n_rows
    shape = src.action_shape
    acts = f"{shape[0]} actions" if len(set(shape)) == 1 else f"{list(shape)} actions"
    name = str(args.data)
    describe = (
        f"{name}: {n} transitions, {src.n_states} states, {src.n_agents} agents x {acts}; "
        f"{how}, {seconds:.2f} s ({n / max(seconds, 1e-9):.3g} rows/s)"
    )
    summary = _summary(n, src.n_states, shape, src.has_behaviour_prob)
    summary.update(
        files=len(src.files),
        chunks=n_chunks,
        chunk_rows=rows if args.scheduler is None and args.workers is None else None,
        grouping_seconds=seconds,
        rows_per_second=n / max(seconds, 1e-9),
        distinct_pairs=None,  # set by the merge: the (s, u) pairs of the whole log
    )

    merge = _merger(train, test, summary, (Path(store.name) / "all", store))
    return FitData(describe, summary, train, test, n, merge, store)


def _group_pass(
    args: argparse.Namespace, src: Any, rows: int, ipw: bool, spiller: Spiller
) -> tuple[GroupedSplit, str]:
    """The grouping pass over ``src``, streamed or on Dask, and how it was made."""
    key = split_key(args.seed)
    with tqdm(
        total=src.n_rows, desc="grouping", unit="rows", unit_scale=True,
        disable=not _progress(args), leave=False,
    ) as bar:  # fmt: skip
        if args.scheduler is None and args.workers is None:
            split = group_split(
                src.datasets(rows), args.holdout, key, ipw=ipw, progress=bar.update,
                spiller=spiller,
            )  # fmt: skip
            n = split.n_chunks
            return split, f"streamed in {n} chunk{'s' * (n != 1)} of <= {rows} rows"
        with _dask_client(args) as (client, where):
            split = group_split_dask(
                src, client, args.holdout, key, ipw=ipw, progress=bar.update, spiller=spiller
            )
        return split, f"grouped on Dask ({where}) in {split.n_chunks} row groups"


def _merger(
    train: Observations,
    test: Observations,
    summary: dict[str, Any] | None = None,
    stored: tuple[Path, Any] | None = None,
) -> Callable[[], Any]:
    """The merge of the parts for `FitData.take_whole`; it holds the only other
    references to them, and lets them go as it merges (stored a state at a time under
    ``stored`` = (directory, owner of the files), if given: `merge_spilled`). It fills
    ``summary``'s distinct_pairs (the (s, u) pairs of the whole log)."""
    held = [train, test]

    def merge() -> Observations:
        # Stored parts: their files go as each state is merged (nothing else holds them).
        whole = merge_taking(held) if stored is None else merge_spilled(held, *stored, drop=True)
        if summary is not None:
            summary["distinct_pairs"] = int(sum(o.n_distinct for o in whole.states))
        return whole

    return merge


@contextlib.contextmanager
def _dask_client(args: argparse.Namespace) -> Iterator[tuple[Any, str]]:
    """A Dask client of ``--scheduler``, or of a local cluster of ``--workers`` workers."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ValueError(
            "--scheduler / --workers need Dask's distributed scheduler: pip install "
            "'dask[distributed]'."
        ) from None
    if args.scheduler is not None:
        try:
            client = Client(args.scheduler, timeout=SCHEDULER_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise ValueError(
                f"--scheduler {args.scheduler!r}: no Dask scheduler answered ({exc})."
            ) from None
        with client:
            yield client, args.scheduler
        return
    # Workers in this process, one thread each: their groupings reach the client without a
    # copy, and numpy's sorts release the GIL (np.bincount barely does), so two threads
    # still group a 10^7-row log in 10.7 s against 19.3 s streamed (tabular,
    # bench_fit_scale.py). Worker processes send the groupings over a socket: 131 MB/s
    # measured on that 2-core machine, about what the parallel pass gains for that log.
    with (
        LocalCluster(
            n_workers=args.workers, threads_per_worker=1, processes=False,
            dashboard_address=None, silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):  # fmt: skip
        yield client, f"{args.workers} local worker{'s' * (args.workers != 1)}"
