"""Fits of logs larger than memory: grouped statistics computed a chunk at a time, or on Dask.

Everything the grouped estimators (``Estimator.grouped``: tabular, rtpm and per-state als)
fit from is the per-(s, u) counts and sums of `group_observations`: ALS's normal equations of
every sweep, the ridge paths, the rank choice, the moment tensors of RTPM and the tabular
means are functions of them alone. Those sums add up over any partition of the samples
(`merge_observations`), so one pass over the log (map: group a chunk; reduce: merge)
gives the statistics of every sweep at once, and the fit afterwards touches the m distinct
observed (s, u) only (m <= min(N, |S| prod_i |U_i|)), never the N rows again. The
in-memory fit is the one-chunk case of the same code.

The held-out split must not depend on how the log is cut into chunks either: row t of the
log (0-based, in recording order) is held out when a hash of (key, t) falls below the
fraction (`holdout_mask`, SplitMix64), so any chunking, and any order in which Dask
workers finish, holds out the same rows.

- `group_split(chunks, fraction, key)`: chunks in turn (a `tesseract_mb.chunks.ParquetSource`
  streamed, or one in-memory Dataset), the groupings of both parts merged as a binary counter
  (`group_observations_chunked`'s rule).
- `group_split_dask(source, client, fraction, key)`: runs of consecutive row groups, a few
  per worker, each grouped by one task where the workers can read the files, the runs'
  groupings merged on the client as they arrive; a task lost with its worker is rerun by Dask from
  the files, and the exact sums make the result independent of scheduling.

Counts agree exactly whatever the chunking, and so do the float sums: they are kept as
exact sums rounded once (`tesseract_mb.estimators._exact_sums`; barring a bin whose parts
cancel to far below their size, and values near the float range), so the model fitted
from a log streamed in any chunks, or grouped on Dask, is the model of the log in memory.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..sampling import Dataset
from .observations import Observations, _Merger, group_observations, merge_observations
from .stored import Spiller

__all__ = ["GroupedSplit", "group_split", "group_split_dask", "holdout_mask", "split_key"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def split_key(seed: int) -> int:
    """The 64-bit key of `holdout_mask` for an integer seed (a SeedSequence draw)."""
    return int(np.random.SeedSequence([int(seed), 0x5EED]).generate_state(1, np.uint64)[0])


def holdout_mask(rows: NDArray[np.int64], fraction: float, key: int) -> NDArray[np.bool_]:
    """Which of the log rows ``rows`` are held out: SplitMix64(key + t * golden) / 2^64 below
    ``fraction``, a function of (key, t) alone (written by hand: numpy's generators give a
    stream, not a value per index)."""
    t = np.asarray(rows, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = np.uint64(key) + (t + np.uint64(1)) * _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        z = z ^ (z >> np.uint64(31))
    u = (z >> np.uint64(11)).astype(np.float64) * 2.0**-53
    return u < fraction


@dataclass(frozen=True, eq=False)
class GroupedSplit:
    """The groupings of the training and held-out rows of a log.

    Attributes
    ----------
    train, test : Observations
    n_chunks : int
        Chunks (or pieces) the log was read in.
    """

    train: Observations
    test: Observations
    n_chunks: int = 1

    @property
    def all(self) -> Observations:
        """The grouping of every row (the refit's input)."""
        if self.test.n_samples == 0:
            return self.train
        return merge_observations([self.train, self.test])


class _SplitMerger:
    """The training and held-out groupings of chunks, each merged as a binary counter
    (`group_observations_chunked`'s rule); it takes the only reference to what it adds."""

    def __init__(self, spiller: Spiller | None = None, func: str = "group_split") -> None:
        if spiller is not None and not isinstance(spiller, Spiller):
            raise TypeError(
                f"The 'spiller' parameter of {func} must be a "
                "tesseract_mb.estimators.stored.Spiller or None. Got "
                f"{type(spiller).__name__}."
            )
        merge = None if spiller is None else spiller.merge
        self.train, self.test = _Merger(merge), _Merger(merge)
        self.spiller = spiller

    def add(self, pair: list[Observations]) -> None:
        """Add [train, test] groupings of one chunk (the list is emptied)."""
        self.test.add(pair.pop())
        self.train.add(pair.pop())

    def result(self, n_chunks: int) -> GroupedSplit:
        train, test = self.train.result(), self.test.result()
        if self.spiller is not None:  # stored, even if a part was never merged
            train, test = self.spiller.stored(train), self.spiller.stored(test)
        return GroupedSplit(train, test, n_chunks)


def _split_chunk(
    offset: int, chunk: Dataset, fraction: float, key: int, ipw: bool
) -> list[Observations]:
    """[train grouping, test grouping] of one chunk starting at log row ``offset``."""
    test = holdout_mask(np.arange(offset, offset + chunk.n_samples), fraction, key)
    return [
        group_observations(chunk.subset(~test), ipw=ipw),
        group_observations(chunk.subset(test), ipw=ipw),
    ]


def group_split(
    chunks: Iterable[tuple[int, Dataset]],
    fraction: float,
    key: int,
    *,
    ipw: bool = True,
    progress: Callable[[int], None] | None = None,
    spiller: Spiller | None = None,
) -> GroupedSplit:
    """The grouped training and held-out parts of a log given as (offset, Dataset) chunks.

    Parameters
    ----------
    chunks : iterable of (int, Dataset)
        Every chunk with the log row it starts at, e.g. ``ParquetSource.datasets(rows)``,
        or ``[(0, dataset)]`` for a log in memory.
    fraction : float in [0, 1)
        Rows held out (`holdout_mask`); 0 holds out none.
    key : int
        The split's key (`split_key`).
    ipw : bool, default True
        Keep the importance-weighted sums (`group_observations`); only rtpm uses them.
    progress : callable(rows), optional
        Called after each chunk with its number of rows.
    spiller : `tesseract_mb.estimators.stored.Spiller`, optional
        Write the large merges, and the result, to its files (stored groupings), so that
        the pass holds the small parts and one state's merge, not every state's sums.

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> d = sample_transitions(m, uniform_policy(2, 3, 4), 1000, rng=1)
    >>> whole = group_split([(0, d)], 0.1, split_key(0))
    >>> idx = np.arange(1000)
    >>> parts = [(a, d.subset((idx >= a) & (idx < a + 300))) for a in range(0, 1000, 300)]
    >>> cut = group_split(parts, 0.1, split_key(0))
    >>> whole.test.n_samples == cut.test.n_samples, cut.n_chunks
    (True, 4)
    """
    parts = _SplitMerger(spiller)
    n = 0
    for offset, chunk in chunks:
        rows = chunk.n_samples
        parts.add(_split_chunk(offset, chunk, fraction, key, ipw))
        del chunk  # not held while the next one is read
        n += 1
        if progress is not None:
            progress(rows)
    if n == 0:
        raise ValueError("The 'chunks' parameter of group_split must hold at least one chunk.")
    return parts.result(n)


# ------------------------------------------------------------------------------ Dask


def _batch_split(
    source: Any, pieces: Sequence[Any], fraction: float, key: int, ipw: bool
) -> GroupedSplit:
    """A worker's task: read a run of row groups in turn, split each and group both parts,
    merged as `group_split` merges chunks."""
    parts = _SplitMerger()
    for piece in pieces:
        chunk = source.read_piece(piece).dataset()
        parts.add(_split_chunk(piece.offset, chunk, fraction, key, ipw))
    return parts.result(len(pieces))


def _runs(pieces: Sequence[Any], n: int) -> list[list[Any]]:
    """``pieces`` cut into at most ``n`` runs of consecutive pieces of about equal rows."""
    total = sum(p.n_rows for p in pieces)
    runs: list[list[Any]] = [[] for _ in range(max(1, min(n, len(pieces))))]
    seen = 0
    for p in pieces:
        runs[min(len(runs) - 1, seen * len(runs) // max(total, 1))].append(p)
        seen += p.n_rows
    return [r for r in runs if r]


def group_split_dask(
    source: Any,
    client: Any,
    fraction: float,
    key: int,
    *,
    ipw: bool = True,
    tasks_per_worker: int = 2,
    progress: Callable[[int], None] | None = None,
    spiller: Spiller | None = None,
) -> GroupedSplit:
    """`group_split` of a `tesseract_mb.chunks.ParquetSource` (its sizes known, as
    `tesseract_mb.chunks.open_parquet` returns it) on a Dask cluster.

    The row groups are cut into runs of consecutive row groups, ``tasks_per_worker`` per
    worker; each run is read, checked, split and grouped by one task on a worker (the
    workers must see the files at the same paths), as `group_split` does a chunk at a time,
    and the client merges the runs' groupings as they arrive. A task lost with its worker is
    rerun by Dask from the files; the sums are exact, so neither that nor the order in which
    tasks finish changes the result. ``ipw`` and ``spiller`` (on the client) are
    `group_split`'s.

    Returns
    -------
    GroupedSplit
        Equal to `group_split`'s, counts and sums; its ``n_chunks`` counts the row groups.
    """
    from distributed import as_completed

    pieces = source.pieces()
    n_workers = max(1, len(client.scheduler_info().get("workers", {})))
    runs = _runs(pieces, n_workers * max(1, tasks_per_worker))
    futures = [
        client.submit(_batch_split, source, run, fraction, key, ipw, pure=False) for run in runs
    ]
    rows = {f.key: sum(p.n_rows for p in run) for f, run in zip(futures, runs, strict=True)}
    # Merged on the client as they arrive (exact sums: the order does not matter): the
    # binary counter holds O(log runs) groupings, not all of them.
    parts = _SplitMerger(spiller, "group_split_dask")
    for future in as_completed(futures):
        run = future.result()
        future.release()
        parts.add([run.train, run.test])
        del run
        if progress is not None:
            progress(rows[future.key])
    return parts.result(len(pieces))
