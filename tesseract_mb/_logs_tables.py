"""A CSV or Parquet transitions file's canonical columns as numpy arrays (`_Table`).

pyarrow parses the file; a cell that is no number or a ragged row is recorded (`_Stop`)
rather than raised, and the csv-module line scans locate it. Used by `tesseract_mb.logs`
(reading) and `_logs_checks` (quoting the offending cell).
"""

from __future__ import annotations

import csv
import gzip
import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from ._logs_layout import _Col
from .exceptions import TransitionFileError

# Cells read as missing (pyarrow's null_values for CSV, and for Parquet string columns).
_NULLS = ("", "NA", "N/A", "NaN", "nan", "NULL", "null")
# A number, as the text readers accept it (after trimming whitespace).
_NUMBER = r"^[+-]?(\d+\.?\d*([eE][+-]?\d+)?|\.\d+([eE][+-]?\d+)?|inf|infinity|nan)$"
# An integer written plainly, parsed exactly (as int64) rather than as a float.
_PLAIN_INT = r"^-?\d{1,19}$"


def _pyarrow() -> Any:
    try:
        import pyarrow
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "Reading and writing CSV / Parquet transitions needs pyarrow, a dependency of "
            "tesseract-mb: pip install pyarrow."
        ) from exc
    return pyarrow


# --------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class _Stop:
    """A problem found while parsing: a ragged row (``col`` None) or a cell that is no number."""

    row: int  # 0-based data row
    col: _Col | None
    got: str  # the offending text, or the field count of a ragged row
    line: int | None = None

    def key(self) -> tuple[int, int]:
        """Order of problems: row, then the file's column order."""
        return self.row, -1 if self.col is None else self.col.index


@dataclass
class _Table:
    """The canonical columns of a file as arrays (int64 or float64), before any checks.

    ``missing`` marks null cells. ``stop`` is a problem found while parsing at data row
    ``stop.row``: only the rows before it are kept, and it is reported unless one of them has
    a problem of its own. ``text`` keeps Parquet string columns (to quote a bad cell);
    ``width`` is the number of header columns; errors name row ``offset + row + 1``.
    """

    values: dict[str, NDArray[Any]]
    missing: dict[str, NDArray[np.bool_]]
    n_rows: int
    stop: _Stop | None = None
    text: dict[str, Any] = field(default_factory=dict)
    width: int = 0
    offset: int = 0  # data rows of the file before this table (a chunk of a streamed file)

    def truncate(self, stop: _Stop) -> None:
        """Keep the rows before ``stop`` and record it as the problem found while parsing."""
        self.values = {r: v[: stop.row] for r, v in self.values.items()}
        self.missing = {r: m[: stop.row] for r, m in self.missing.items()}
        self.n_rows = min(self.n_rows, stop.row)
        self.stop = stop


def _parse_text(
    arr: Any, *, integer: bool
) -> tuple[NDArray[Any], NDArray[np.bool_], NDArray[np.bool_], Any]:
    """Numbers from an Arrow string column, vectorised.

    Returns the values, the missing cells, the cells that are not numbers, and the column as
    valid UTF-8 (undecodable bytes replaced) to quote them. An ``integer`` column whose
    numbers are all plain integers comes back as exact int64 (episode ids beyond 2**53).
    """
    pa = _pyarrow()
    import pyarrow.compute as pc

    try:
        t = pc.utf8_trim_whitespace(arr)
    except pa.ArrowInvalid:  # bytes that are not UTF-8 (read with check_utf8=False)
        cells = pc.cast(arr, pa.binary()).to_pylist()
        arr = pa.array([None if b is None else b.decode("utf-8", "replace") for b in cells])
        t = pc.utf8_trim_whitespace(arr)
    null = pc.fill_null(pc.or_(pc.is_null(t), pc.is_in(t, value_set=pa.array(_NULLS))), True)
    ok = pc.fill_null(pc.match_substring_regex(t, _NUMBER, ignore_case=True), False)
    missing = np.asarray(null.to_numpy(zero_copy_only=False), dtype=bool)
    number = np.asarray(ok.to_numpy(zero_copy_only=False), dtype=bool)
    junk = ~missing & ~number
    none = pa.scalar(None, pa.string())
    if integer:
        plain = pc.fill_null(pc.match_substring_regex(t, _PLAIN_INT), False)
        if np.array_equal(np.asarray(plain.to_numpy(zero_copy_only=False), dtype=bool), number):
            try:
                ints = pc.fill_null(pc.cast(pc.if_else(plain, t, none), pa.int64()), 0)
            except pa.ArrowInvalid:  # beyond int64: read as floats, reported out of range
                pass
            else:
                return np.asarray(ints.to_numpy(), dtype=np.int64), missing, junk, arr
    vals = pc.cast(pc.if_else(ok, t, none), pa.float64())
    values = np.asarray(vals.to_numpy(zero_copy_only=False), dtype=np.float64)
    return values, missing, junk, arr


def _arrow_table(table: Any, cols: list[_Col], names: list[str], width: int) -> _Table:
    """Numpy arrays from an Arrow table of integer, float, null or string columns."""
    pa = _pyarrow()
    n_rows = table.num_rows
    values: dict[str, NDArray[Any]] = {}
    missing: dict[str, NDArray[np.bool_]] = {}
    text: dict[str, Any] = {}
    stop: _Stop | None = None
    for c, name in zip(cols, names, strict=True):
        arr = table.column(name)
        typ = arr.type
        if pa.types.is_null(typ):
            values[c.role] = np.full(n_rows, np.nan)
            missing[c.role] = np.ones(n_rows, dtype=bool)
        elif pa.types.is_string(typ) or pa.types.is_large_string(typ):
            values[c.role], missing[c.role], junk, arr = _parse_text(arr, integer=c.integer)
            text[c.role] = arr
            bad = np.flatnonzero(junk)
            if bad.size and (stop is None or (int(bad[0]), c.index) < stop.key()):
                stop = _Stop(int(bad[0]), c, str(arr[int(bad[0])].as_py()))
        else:
            values[c.role], missing[c.role] = _numeric(arr)
    out = _Table(values, missing, n_rows, text=text, width=width)
    if stop is not None:
        out.truncate(stop)
    return out


def _numeric(arr: Any) -> tuple[NDArray[Any], NDArray[np.bool_]]:
    """An Arrow integer or float column as int64 or float64 values and a null mask."""
    n = len(arr)
    nulls = arr.null_count
    miss = (
        np.asarray(arr.is_null().to_numpy(zero_copy_only=False), dtype=bool)
        if nulls
        else np.zeros(n, dtype=bool)
    )
    raw = np.asarray((arr.fill_null(0) if nulls else arr).to_numpy())
    if raw.dtype.kind == "f":
        vals: NDArray[Any] = raw.astype(np.float64, copy=False)
        if nulls:
            vals = np.where(miss, np.nan, vals)
    elif raw.dtype.kind == "u" and raw.size and raw.max() > np.iinfo(np.int64).max:
        vals = raw.astype(np.float64)  # beyond int64: the integer check reports it
    else:
        vals = raw.astype(np.int64, copy=False)
    return vals, miss


# --------------------------------------------------------------------------- CSV


def _open_text(path: Path, errors: str = "replace") -> IO[str]:
    """The file as text for the `csv` module (gzip-decompressed for ``.gz``)."""
    raw = gzip.open(path, "rb") if path.name.lower().endswith(".gz") else open(path, "rb")  # noqa: SIM115
    return io.TextIOWrapper(raw, encoding="utf-8-sig", errors=errors, newline="")


def _csv_header(path: Path, where: str) -> tuple[list[str], int]:
    """The header's column names and the number of lines it spans."""
    p = str(path)
    gz = " gzip-compressed" if path.name.lower().endswith(".gz") else ""
    try:
        with _open_text(path) as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            n_lines = reader.line_num
    except csv.Error as exc:
        raise TransitionFileError(
            f"{where} is not a readable{gz} CSV file: {exc} (line 1).", path=p, line=1
        ) from exc
    except (OSError, EOFError) as exc:  # gzip.BadGzipFile is an OSError
        raise TransitionFileError(f"{where} cannot be read as{gz} CSV: {exc}.", path=p) from exc
    if header is not None and any("\ufffd" in name for name in header):
        raise TransitionFileError(
            f"{where} is not a{gz} CSV file: its header line is not UTF-8 text.", path=p, line=1
        )
    if header is None:
        raise TransitionFileError(
            f"{where} is empty: it needs a header line naming the columns and one row per "
            "transition.",
            path=p,
        )
    if not header:
        raise TransitionFileError(
            f"{where} has an empty line 1; the header naming the columns must be line 1.",
            path=p,
            line=1,
        )
    return header, n_lines


def _read_csv(path: Path, header: list[str], header_lines: int, cols: list[_Col]) -> _Table:
    pa = _pyarrow()
    import pyarrow.csv as pacsv

    width = len(header)
    keys = [f"c{c.index}" for c in cols]
    ragged: list[str] = []

    def skip_ragged(row: Any) -> str:
        ragged.append(row.text)
        return "skip"

    gz = path.name.lower().endswith(".gz")

    def read(types: dict[str, Any], *, lenient: bool) -> Any:
        return pacsv.read_csv(
            pa.input_stream(str(path), compression="gzip" if gz else None),
            read_options=pacsv.ReadOptions(
                column_names=[f"c{i}" for i in range(width)],
                # pyarrow skips physical lines: a header with a quoted line break is read as
                # a data row of text and dropped below.
                skip_rows=1 if header_lines == 1 else 0,
            ),
            parse_options=pacsv.ParseOptions(
                newlines_in_values=True, invalid_row_handler=skip_ragged if lenient else None
            ),
            convert_options=pacsv.ConvertOptions(
                column_types=types,
                include_columns=keys,
                null_values=list(_NULLS),
                strings_can_be_null=True,
                quoted_strings_can_be_null=True,
                check_utf8=False,  # a bad byte in a cell is a cell that is not a number
            ),
        )

    try:
        if header_lines == 1:
            floats = {f"c{c.index}": pa.float64() for c in cols if not c.integer}
            ints = {f"c{c.index}": pa.int64() for c in cols if c.integer}
            # Plain integers parse fastest as int64. Then let pyarrow choose int64 or
            # float64 per column ("3.0" is an integer written as a float; checked integral
            # later), so that a column of large episode ids stays exact.
            for types in ({**floats, **ints}, floats):
                try:
                    table = read(types, lenient=False)
                except pa.ArrowInvalid:
                    continue
                kinds = [table.column(k).type for k in keys]
                if all(pa.types.is_integer(t) or pa.types.is_floating(t) for t in kinds):
                    return _arrow_table(table, cols, keys, width)
        # Something is wrong (or unusual): read the columns as text, skipping ragged rows,
        # and find the first cell that is not a number and the first ragged row.
        table = read({k: pa.string() for k in keys}, lenient=True)
        if header_lines != 1:
            table = table.slice(1)
        out = _arrow_table(table, cols, keys, width)
    except (pa.ArrowException, OSError) as exc:
        raise TransitionFileError(
            f"Transitions file {str(path)!r} cannot be read as CSV: {exc}", path=str(path)
        ) from exc
    if ragged:
        stop = _first_ragged(path, width)
        if stop is None:  # pyarrow and the csv module disagree: quote pyarrow
            raise TransitionFileError(
                f"Transitions file {str(path)!r} has a row with a different number of fields "
                f"than the header ({width}): {ragged[0][:200]!r}.",
                path=str(path),
            )
        if out.stop is None or stop.row <= out.stop.row:
            out.truncate(stop)
    return out


def _records(path: Path) -> Iterator[tuple[int, list[str]]]:
    """Non-empty records after the header, each with the line it starts on."""
    with _open_text(path) as fh:
        reader = csv.reader(fh)
        next(reader, None)
        end = reader.line_num
        for record in reader:
            start, end = end + 1, reader.line_num
            if record:
                yield start, record


def _first_ragged(path: Path, width: int) -> _Stop | None:
    """The first data row whose field count differs from the header's (a line-by-line scan)."""
    try:
        for row, (line, record) in enumerate(_records(path)):
            if len(record) != width:
                return _Stop(row, None, str(len(record)), line)
    except (csv.Error, OSError, EOFError):
        pass
    return None


def _csv_locate(path: Path, row: int, index: int | None) -> tuple[int | None, str | None]:
    """The line where data row ``row`` (0-based) starts, and its cell at ``index``."""
    try:
        for k, (line, record) in enumerate(_records(path)):
            if k == row:
                text = record[index] if index is not None and index < len(record) else None
                return line, text
    except (csv.Error, OSError, EOFError):
        pass
    return None, None


# --------------------------------------------------------------------------- Parquet


def _parquet_file(path: Path, where: str) -> Any:
    pa = _pyarrow()
    import pyarrow.parquet as pq

    try:
        # pre_buffer=False: pyarrow's default pre-buffering keeps the read column chunks
        # as a pass goes on (its allocations grew from 20 to 95 MB over the 20 row groups
        # of benchmarks/bench_fit_scale.py's 2 x 10^7-row log, read 2 x 10^5 rows at a
        # time); without it they stay at 20 MB, in the same time on a local disk.
        return pq.ParquetFile(str(path), pre_buffer=False)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise TransitionFileError(f"{where} is not a Parquet file: {exc}", path=str(path)) from exc


def _read_parquet(pf: Any, cols: list[_Col], where: str, path: str) -> _Table:
    pa = _pyarrow()
    names = [c.name for c in cols]
    try:
        table = pf.read(columns=names)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise TransitionFileError(f"{where} cannot be read as Parquet: {exc}", path=path) from exc
    for c in cols:
        typ = table.column(c.name).type
        ok = pa.types.is_integer(typ) or pa.types.is_floating(typ) or pa.types.is_null(typ)
        if not ok and not (pa.types.is_string(typ) or pa.types.is_large_string(typ)):
            raise TransitionFileError(
                f"{where}, column {c.label()} must be an integer or float column. Got Parquet "
                f"type {typ} instead.",
                path=path,
                column=c.name,
            )
    out = _arrow_table(table, cols, names, len(pf.schema_arrow.names))
    text_cols = [c for c in cols if c.role in out.text]
    if out.stop is None and text_cols:
        # Every cell reads as a number, but Parquet columns have types: ask for numbers.
        c = text_cols[0]
        raise TransitionFileError(
            f"{where}, column {c.label()} must be an integer or float column. Got Parquet "
            "type string (numbers stored as text) instead.",
            path=path,
            column=c.name,
        )
    return out
