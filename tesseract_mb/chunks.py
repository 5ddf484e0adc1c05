"""Logged transitions read a chunk at a time: Parquet files larger than memory.

`open_parquet` opens one or more Parquet files (a glob such as ``'logs/*.parquet'``, files
in sorted order, read as one log) without reading their rows: the column layout is resolved
per file (`tesseract_mb.logs.parse_columns` mappings apply to every file), and the row
counts come from the files' metadata. The returned `ParquetSource` then yields the log as
`Dataset` chunks, either

- ``source.chunks(chunk_rows)``: in recording order, at most ``chunk_rows`` rows converted at
  a time (pyarrow's ``iter_batches``; it decodes one row group at a time), or
- ``source.pieces()`` and ``source.read_piece(piece)``: one row group each, for workers that
  read their own part of the files (the Dask fit of `tesseract_mb.estimators.streaming`
  gives each task a run of consecutive row groups).

Every chunk passes the checks of `tesseract_mb.logs.read_transitions`, and its errors name
the file and the row of that file (1-based), as reading the file whole would. |S| and every
|U_i| must be fixed before the first chunk: given, or inferred as `read_transitions` infers
them (the largest label seen plus one, refusing a stray label), from a first pass over the
state and action columns only (`ParquetSource.infer_sizes`, run by `open_parquet` when a size is not
given). Episode ids are checked but not kept: the grouped statistics that streamed fits
use do not depend on them.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._dataset_columns import _check_inferred
from ._logs_checks import _check_table
from ._logs_layout import _Col, _layout
from ._logs_tables import _arrow_table, _parquet_file, _pyarrow, _Table
from ._validation import check_int
from .exceptions import TransitionFileError
from .logs import _agent_counts, _check_n_actions, _check_readable, _to_dataset, parse_columns
from .sampling import MAX_STATES, Dataset

__all__ = ["ParquetSource", "Piece", "chunk_rows_for", "expand_paths", "open_parquet"]

#: Bytes per converted row and column that a chunk may cost at its peak (the Arrow batch, the
#: float64/int64 arrays and missing masks of the checks, the Dataset's int64 columns, and
#: the sort keys and scatter-sums of the grouping). An upper bound with headroom: the
#: measured cost is about 15 (peak resident set of `fit --method tabular` of a 10-column,
#: 10^6-row log, --chunk-rows 10^6 against 5 x 10^4: +144 MiB for 950000 rows); pyarrow
#: decodes a whole row group at once, which a chunk smaller than a row group does not bound.
#: The grouped sums are held besides, 8 (n + 1 + |S|) + 32 bytes per distinct (s, u) pair
#: and part (16 (2 + |S|) more with rtpm's importance-weighted sums).
BYTES_PER_CELL = 48


def chunk_rows_for(n_columns: int, budget: int = 2**30) -> int:
    """Rows per chunk whose conversion and grouping fit in ``budget`` bytes (default 1 GiB)."""
    return max(1, budget // (BYTES_PER_CELL * (n_columns + 4)))


def expand_paths(path: str | os.PathLike[str]) -> tuple[Path, ...]:
    """The files of ``path``: the file itself, or a glob pattern's matches in sorted order.

    Raises
    ------
    TransitionFileError
        If a pattern matches no file.
    """
    text = os.fspath(path)
    if not any(ch in text for ch in "*?["):
        return (Path(text),)
    found = tuple(Path(p) for p in sorted(glob.glob(text)) if Path(p).is_file())
    if not found:
        raise TransitionFileError(
            f"The pattern {text!r} matches no file; name Parquet files, e.g. 'logs/*.parquet'.",
            path=text,
        )
    return found


@dataclass(frozen=True)
class Piece:
    """One row group of one file of a `ParquetSource`: ``offset`` rows of the log before it."""

    file: int
    row_group: int
    offset: int
    n_rows: int


@dataclass(frozen=True)
class ParquetSource:
    """Parquet files read as one log of transitions, a chunk at a time (see the module).

    Attributes
    ----------
    files : tuple of Path
    layouts : tuple of tuples of _Col
        Each file's canonical columns (its own names and order).
    row_groups : tuple of tuples of int
        Rows of every row group of every file.
    n_states : int or None
    action_counts : int, tuple of int, or None
        |S| and |U_i|: None until given or inferred (`infer_sizes`).
    has_behaviour_prob : bool
        Whether the files log ``behaviour_prob`` (every value is checked to be in (0, 1]).
    """

    files: tuple[Path, ...]
    layouts: tuple[tuple[_Col, ...], ...]
    row_groups: tuple[tuple[int, ...], ...]
    n_states: int | None
    action_counts: int | tuple[int, ...] | None
    has_behaviour_prob: bool

    @property
    def n_rows(self) -> int:
        """Rows (transitions) of all the files."""
        return int(sum(sum(g) for g in self.row_groups))

    @property
    def n_agents(self) -> int:
        return sum(1 for c in self.layouts[0] if c.role.startswith("action_"))

    @property
    def n_columns(self) -> int:
        """Canonical columns read per row."""
        return len(self.layouts[0])

    @property
    def action_shape(self) -> tuple[int, ...]:
        """(|U_1|, ..., |U_n|) (once known)."""
        counts = self.action_counts
        if counts is None:
            raise ValueError("The action counts are not known yet: call infer_sizes() first.")
        return (counts,) * self.n_agents if isinstance(counts, int) else tuple(counts)

    # ------------------------------------------------------------------ reading
    def chunks(self, chunk_rows: int, *, roles: Sequence[str] | None = None) -> Iterator[_Chunk]:
        """The log in recording order, ``chunk_rows`` rows at a time, as checked tables."""
        offset = 0
        for i, path in enumerate(self.files):
            cols = self._cols(i, roles)
            with _parquet_file(path, _where(path)) as pf:
                try:
                    batches = pf.iter_batches(batch_size=chunk_rows, columns=[c.name for c in cols])
                    for batch in batches:
                        rows = batch.num_rows
                        if rows:
                            chunk = self._chunk(batch, cols, i, offset)
                            del batch  # only the converted chunk is held while it is used
                            yield chunk
                            del chunk
                            offset += rows
                except _arrow_errors() as exc:
                    raise _unreadable(path, exc) from exc

    def datasets(self, chunk_rows: int) -> Iterator[tuple[int, Dataset]]:
        """(offset, Dataset) for every chunk of at most ``chunk_rows`` rows, in order."""
        for chunk in self.chunks(chunk_rows):
            offset, data = chunk.offset, chunk.dataset()
            del chunk  # its tables are not held beside the Dataset
            yield offset, data
            del data

    def pieces(self) -> list[Piece]:
        """Every row group of every file, with its offset in the log."""
        out, offset = [], 0
        for i, groups in enumerate(self.row_groups):
            for g, rows in enumerate(groups):
                out.append(Piece(i, g, offset, rows))
                offset += rows
        return out

    def read_piece(self, piece: Piece, *, roles: Sequence[str] | None = None) -> _Chunk:
        """One row group as a checked table."""
        path = self.files[piece.file]
        cols = self._cols(piece.file, roles)
        with _parquet_file(path, _where(path)) as pf:
            try:
                table = pf.read_row_group(piece.row_group, columns=[c.name for c in cols])
            except _arrow_errors() as exc:
                raise _unreadable(path, exc) from exc
        return self._chunk(table, cols, piece.file, piece.offset)

    def infer_sizes(self, chunk_rows: int) -> ParquetSource:
        """The source with |S| and |U_i| known: those not given inferred from one pass over
        the state and action columns (`read_transitions`' rule and stray-label guard)."""
        if self.n_states is not None and self.action_counts is not None:
            return self
        labels: dict[str, NDArray[np.int64]] = {}
        for chunk in self.chunks(chunk_rows, roles=_ID_ROLES):
            add_labels(labels, chunk.labels())
        return self.with_labels(labels)

    def with_labels(self, labels: Mapping[str, NDArray[np.int64]]) -> ParquetSource:
        """The source with the sizes not given inferred from the distinct labels per column."""
        where = (
            _where(self.files[0]) if len(self.files) == 1 else f"Transitions files {_names(self)}"
        )
        try:
            ns = self.n_states
            if ns is None:
                both = np.union1d(labels["state"], labels["next_state"])
                _check_inferred(both, "'states' / 'next_states'", "n_states", "read_transitions")
                ns = int(both.max()) + 1
            counts = self.action_counts
            if counts is None:
                tops = []
                for i in range(self.n_agents):
                    lab = labels[f"action_{i}"]
                    _check_inferred(lab, "'actions'", "n_actions", "read_transitions", agent=i)
                    tops.append(int(lab.max()) + 1)
                counts = tuple(tops)
        except ValueError as exc:
            raise TransitionFileError(
                f"{where} is not a valid dataset: {exc}", path=str(self.files[0])
            ) from exc
        return replace(self, n_states=ns, action_counts=counts)

    # ------------------------------------------------------------------ internals
    def _cols(self, i: int, roles: Sequence[str] | None) -> list[_Col]:
        cols = list(self.layouts[i])
        if roles is not None:
            cols = [c for c in cols if c.role in roles or c.role.startswith("action_")]
        return cols

    def _chunk(self, batch: Any, cols: list[_Col], file: int, offset: int) -> _Chunk:
        pa = _pyarrow()
        table = batch if isinstance(batch, pa.Table) else pa.Table.from_batches([batch])
        path = self.files[file]
        names = [c.name for c in cols]
        out = _arrow_table(table, cols, names, len(self.layouts[file]))
        out.offset = offset - self._file_offset(file)  # errors name the file's own row
        _check_table(
            out, cols, path=path, fmt="parquet", n_states=self.n_states,
            n_actions=self.action_counts,
        )  # fmt: skip
        return _Chunk(self, out, cols, path, offset)

    def _file_offset(self, file: int) -> int:
        return int(sum(sum(g) for g in self.row_groups[:file]))


_ID_ROLES = ("state", "next_state")


def add_labels(into: dict[str, NDArray[np.int64]], more: Mapping[str, NDArray[np.int64]]) -> None:
    """Union the distinct labels per column of ``more`` into ``into``."""
    for role, lab in more.items():
        into[role] = lab if role not in into else np.union1d(into[role], lab)


@dataclass
class _Chunk:
    """One checked piece of a `ParquetSource`: rows ``offset`` .. ``offset + n_rows`` of the
    log."""

    source: ParquetSource
    table: _Table
    cols: list[_Col]
    path: Path
    offset: int

    @property
    def n_rows(self) -> int:
        return self.table.n_rows

    def labels(self) -> dict[str, NDArray[np.int64]]:
        """The distinct labels of the state, next-state and action columns."""
        return {
            c.role: np.unique(self.table.values[c.role].astype(np.int64))
            for c in self.cols
            if c.integer and c.role != "episode"
        }

    def dataset(self) -> Dataset:
        """The chunk as a Dataset of the source's sizes (no episode ids)."""
        src = self.source
        cols = [c for c in self.cols if c.role != "episode"]
        where = _where(self.path)
        return _to_dataset(
            self.table, cols, src.n_states, src.action_counts, "unknown", where, str(self.path)
        )


def _where(path: Path) -> str:
    return f"Transitions file {str(path)!r}"


def _names(src: ParquetSource) -> str:
    shown = ", ".join(repr(str(p)) for p in src.files[:3])
    return shown + (f" and {len(src.files) - 3} more" if len(src.files) > 3 else "")


def _arrow_errors() -> tuple[type[BaseException], ...]:
    return (_pyarrow().ArrowException, OSError)


def _unreadable(path: Path, exc: BaseException) -> TransitionFileError:
    return TransitionFileError(f"{_where(path)} cannot be read as Parquet: {exc}", path=str(path))


def _check_types(pf: Any, cols: list[_Col], path: Path) -> None:
    """Refuse a canonical column that is not stored as integers or floats."""
    pa = _pyarrow()
    schema = pf.schema_arrow
    for c in cols:
        typ = schema.field(c.name).type
        if not (pa.types.is_integer(typ) or pa.types.is_floating(typ) or pa.types.is_null(typ)):
            raise TransitionFileError(
                f"{_where(path)}, column {c.label()} must be an integer or float column. Got "
                f"Parquet type {typ} instead.",
                path=str(path),
                column=c.name,
            )


def open_parquet(
    path: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    columns: str | Mapping[str, str] | None = None,
    n_states: int | None = None,
    n_actions: int | Sequence[int] | None = None,
    chunk_rows: int | None = None,
) -> ParquetSource:
    """Open Parquet files as one log to read in chunks (see the module docstring).

    Parameters
    ----------
    path : path, glob pattern, or sequence of paths
        ``'logs/*.parquet'`` reads the matches in sorted order.
    columns, n_states, n_actions
        As for `tesseract_mb.logs.read_transitions`.
    chunk_rows : int >= 1, optional
        Rows per chunk of the pass that infers |S| or |U_i| when not given (default:
        `chunk_rows_for` the columns, what fits in 1 GiB).

    Returns
    -------
    ParquetSource
        With |S| and |U_i| known.

    Raises
    ------
    TransitionFileError
        For a missing or unreadable file, a file that is not Parquet, missing columns, a
        column stored as anything but integers or floats, files with different agents or
        optional columns, no rows at all, or (from the pass inferring the sizes) a bad cell.
    """
    f = "open_parquet"
    paths: tuple[Path, ...]
    if isinstance(path, str | os.PathLike):
        paths = expand_paths(path)
    else:
        paths = tuple(p for item in path for p in expand_paths(item))
    if not paths:
        raise ValueError(f"The 'path' parameter of {f} names no file.")
    mapping = parse_columns(columns)
    if n_states is not None:
        n_states = check_int(n_states, "n_states", low=1, high=MAX_STATES, func=f)
    counts = _check_n_actions(n_actions, f)
    layouts, groups = [], []
    for p in paths:
        _check_readable(p, _where(p), "parquet")
        with _parquet_file(p, _where(p)) as pf:
            cols = _layout(list(pf.schema_arrow.names), mapping, str(p))
            _check_types(pf, cols, p)
            meta = pf.metadata
            groups.append(tuple(meta.row_group(g).num_rows for g in range(meta.num_row_groups)))
        if layouts and sorted(c.role for c in cols) != sorted(c.role for c in layouts[0]):
            raise TransitionFileError(
                f"{_where(p)} has the canonical columns {sorted(c.role for c in cols)}, but "
                f"{str(paths[0])!r} has {sorted(c.role for c in layouts[0])}; the files of one "
                "log need the same agents and optional columns.",
                path=str(p),
            )
        layouts.append(tuple(cols))
    counts = _agent_counts(counts, list(layouts[0]), _where(paths[0]), str(paths[0]))
    src = ParquetSource(
        files=paths,
        layouts=tuple(layouts),
        row_groups=tuple(groups),
        n_states=n_states,
        action_counts=counts,
        has_behaviour_prob=any(c.role == "behaviour_prob" for c in layouts[0]),
    )
    if src.n_rows == 0:
        raise TransitionFileError(
            f"Transitions file {str(paths[0])!r} has no rows; it needs one row per transition.",
            path=str(paths[0]),
        )
    return src.infer_sizes(chunk_rows or chunk_rows_for(src.n_columns))
