"""Logged transitions on disk: CSV, Parquet and the toolkit's own ``.npz`` datasets.

A researcher's own multi-agent transitions enter the toolkit here, one row per transition.
The canonical columns are ``state``, ``action_0`` .. ``action_{n-1}`` (n >= 1 agents,
consecutive from 0), ``reward`` and ``next_state``, with an optional ``episode`` (any integer
trajectory id) and ``behaviour_prob`` (the logging policy's probability of the joint action,
in (0, 1]; only the importance-weighted estimators need it). Other columns are ignored; a
file with other names is read through a ``columns`` mapping (`parse_columns`).

Reading is vectorised: pyarrow parses the file and every check is an array operation. When
pyarrow rejects a CSV file, its columns are read again as text (skipping ragged rows) to find
the first bad cell; only the error path scans lines in Python (the `csv` module), to find a
ragged row and the line where the offending row starts. Every problem with a file is a
`TransitionFileError` naming the file, the data row (and, for CSV, the line), the column and
what is allowed; the first offending row is reported.

pyarrow (a dependency) reads and writes CSV and Parquet; ``.npz`` datasets are read
with numpy alone.
"""

from __future__ import annotations

import csv
import gzip
import io
import numbers
import os
import re
import stat
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from ._io import atomic_write
from ._validation import NONE, Checked, Instance, Int, Options, check_int, validate_params
from .exceptions import TransitionFileError
from .sampling import (
    DATASET_NOISES,
    MAX_ACTIONS,
    MAX_STATES,
    Dataset,
    load_dataset,
    save_dataset,
)

__all__ = [
    "CANONICAL",
    "FORMATS",
    "TransitionFileError",
    "parse_columns",
    "read_transitions",
    "transition_format",
    "write_transitions",
]

#: The canonical column names besides the per-agent ``action_<i>`` columns.
CANONICAL: tuple[str, ...] = ("state", "reward", "next_state", "episode", "behaviour_prob")
#: The file formats `read_transitions` and `write_transitions` know.
FORMATS: tuple[str, ...] = ("csv", "parquet", "npz")

_SUFFIXES: dict[str, str] = {
    ".csv": "csv",
    ".csv.gz": "csv",
    ".parquet": "parquet",
    ".pq": "parquet",
    ".npz": "npz",
}
_REQUIRED = ("state", "reward", "next_state")
_OPTIONAL = ("episode", "behaviour_prob")
_FLOAT_ROLES = ("reward", "behaviour_prob")
_ACTION = re.compile(r"action_(0|[1-9][0-9]*)")
# Cells read as missing (pyarrow's null_values for CSV, and for Parquet string columns).
_NULLS = ("", "NA", "N/A", "NaN", "nan", "NULL", "null")
# A number, as the text readers accept it (after trimming whitespace).
_NUMBER = r"^[+-]?(\d+\.?\d*([eE][+-]?\d+)?|\.\d+([eE][+-]?\d+)?|inf|infinity|nan)$"
# An integer written plainly, parsed exactly (as int64) rather than as a float.
_PLAIN_INT = r"^-?\d{1,19}$"
# Integers stored as floats must convert to int64 exactly.
_INT_LIMIT = 2.0**63
_MAX_LISTED = 20


# --------------------------------------------------------------------------- parameters

_PATH = Instance((str, os.PathLike), "a str or path-like")
_COLUMNS = "a 'canonical=yours,...' string, a mapping of canonical names to the file's, or None"
_FORMAT = (Options(FORMATS), NONE)


@validate_params(spec=Checked(_COLUMNS))
def parse_columns(spec: str | Mapping[str, str] | None) -> dict[str, str]:
    """Read a column mapping: canonical name -> the file's column name.

    Parameters
    ----------
    spec : str, mapping or None
        ``"state=s,next_state=s2,reward=r,action_0=a,action_1=b"`` (the CLI's ``--columns``;
        whitespace around names is dropped), or a mapping with the same content. Keys are
        canonical names (`CANONICAL`) or ``action_<i>``; if any action is mapped, the mapped
        actions are the agents and must be ``action_0`` .. ``action_{n-1}``. Values are
        non-empty and distinct. Canonical names left out keep their own name in the file.

    Returns
    -------
    dict
        ``{}`` for None or an empty string.

    Raises
    ------
    TypeError
        If ``spec`` (or a key or value of a mapping) is not a string.
    ValueError
        For an unknown key, an empty name, a key or a file column given twice, or action
        keys that are not consecutive from ``action_0``.

    Examples
    --------
    >>> parse_columns("state=s, next_state=s2, reward=r, action_0=a, action_1=b")
    {'state': 's', 'next_state': 's2', 'reward': 'r', 'action_0': 'a', 'action_1': 'b'}
    >>> parse_columns(None)
    {}
    """
    f = "parse_columns"
    if spec is None:
        return {}
    pairs: list[tuple[str, str]] = []
    if isinstance(spec, str):
        text = spec.strip()
        for item in text.split(",") if text else []:
            key, sep, value = item.partition("=")
            if not sep:
                raise ValueError(
                    f"The 'columns' parameter of {f} must be comma-separated canonical=yours "
                    f"pairs, e.g. 'state=s,reward=r'. Got the entry {item.strip()!r} (no '=') "
                    f"in {spec!r}."
                )
            pairs.append((key.strip(), value.strip()))
    elif isinstance(spec, Mapping):
        for key, value in spec.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise TypeError(
                    f"The 'columns' parameter of {f} must map strings to strings. "
                    f"Got {key!r}: {value!r}."
                )
            pairs.append((key, value))
    else:
        raise TypeError(
            f"The 'columns' parameter of {f} must be a 'canonical=yours,...' string, a mapping "
            f"or None. Got {type(spec).__name__} instead."
        )
    out: dict[str, str] = {}
    for key, value in pairs:
        if key not in CANONICAL and not _ACTION.fullmatch(key):
            allowed = ", ".join(repr(c) for c in CANONICAL)
            raise ValueError(
                f"The 'columns' parameter of {f} has the unknown key {key!r}; keys must be "
                f"{allowed} or action_<i> (i = 0, 1, ...)."
            )
        if not value:
            raise ValueError(
                f"The 'columns' parameter of {f} gives an empty file column name for {key!r}."
            )
        if key in out:
            raise ValueError(f"The 'columns' parameter of {f} gives {key!r} twice.")
        taken = [k for k, v in out.items() if v == value]
        if taken:
            raise ValueError(
                f"The 'columns' parameter of {f} maps both {taken[0]!r} and {key!r} to the file "
                f"column {value!r}; every canonical column needs its own file column."
            )
        out[key] = value
    agents = sorted(int(k[len("action_") :]) for k in out if _ACTION.fullmatch(k))
    if agents and agents != list(range(len(agents))):
        missing = sorted(set(range(agents[-1] + 1)) - set(agents))
        raise ValueError(
            f"The 'columns' parameter of {f} maps the actions "
            f"{', '.join(f'action_{i}' for i in agents)}: mapped actions are the agents and "
            f"must be consecutive from action_0 (missing action_{missing[0]}; map an action "
            f"column to itself, e.g. action_0=action_0, to keep its name)."
        )
    return out


@validate_params(path=_PATH)
def transition_format(path: str | os.PathLike[str]) -> str:
    """The format of a transitions file, from its suffix.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    str
        ``"csv"`` for ``.csv`` and ``.csv.gz``, ``"parquet"`` for ``.parquet`` and ``.pq``,
        ``"npz"`` for ``.npz`` (case-insensitive).

    Raises
    ------
    ValueError
        For any other suffix, naming the allowed ones.

    Examples
    --------
    >>> transition_format("logs/run1.csv.gz"), transition_format("run1.PQ")
    ('csv', 'parquet')
    """
    name = Path(path).name.lower()
    for suffix, fmt in _SUFFIXES.items():
        if name.endswith(suffix) and len(name) > len(suffix):
            return fmt
    allowed = ", ".join(_SUFFIXES)
    raise ValueError(
        f"The 'path' parameter of transition_format must end in one of {allowed}. "
        f"Got {str(path)!r} instead (or pass format= explicitly)."
    )


def _format_of(path: Path, format: str | None) -> str:
    """``format`` (declared one of `FORMATS` or None by the caller), else from the suffix."""
    return transition_format(path) if format is None else format


def _check_n_actions(n_actions: Any, func: str) -> int | tuple[int, ...] | None:
    if n_actions is None:
        return None
    if isinstance(n_actions, np.ndarray) and n_actions.ndim == 0:
        n_actions = n_actions.item()
    if isinstance(n_actions, numbers.Integral) and not isinstance(n_actions, bool):
        return check_int(n_actions, "n_actions", low=1, high=MAX_ACTIONS, func=func)
    if isinstance(n_actions, str | bytes) or not isinstance(n_actions, Sequence | np.ndarray):
        raise TypeError(
            f"The 'n_actions' parameter of {func} must be an int or a sequence of ints (one "
            f"per agent). Got {n_actions!r} instead."
        )
    counts = tuple(check_int(c, "n_actions", low=1, high=MAX_ACTIONS, func=func) for c in n_actions)
    if not counts:
        raise ValueError(
            f"The 'n_actions' parameter of {func} must be an int or a non-empty sequence of "
            "ints. Got an empty sequence instead."
        )
    return counts


def _pyarrow() -> Any:
    try:
        import pyarrow
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "Reading and writing CSV / Parquet transitions needs pyarrow, a dependency of "
            "tesseract-mb: pip install pyarrow."
        ) from exc
    return pyarrow


# --------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class _Col:
    """One canonical column: its role, the file's name for it and its 0-based position."""

    role: str
    name: str
    index: int

    @property
    def integer(self) -> bool:
        return self.role not in _FLOAT_ROLES

    def label(self) -> str:
        return repr(self.name) if self.name == self.role else f"{self.name!r} ({self.role})"


def _listing(names: Sequence[str]) -> str:
    shown = [repr(n) for n in names[:_MAX_LISTED]]
    more = f", ... ({len(names) - _MAX_LISTED} more)" if len(names) > _MAX_LISTED else ""
    return "[" + ", ".join(shown) + more + "]"


def _layout(header: Sequence[str], mapping: Mapping[str, str], path: str) -> list[_Col]:
    """Resolve every canonical column to a column of the file (file order)."""
    where = f"Transitions file {path!r}"
    has = f"It has the columns {_listing(header)}"
    positions: dict[str, list[int]] = {}
    for i, name in enumerate(header):
        positions.setdefault(name, []).append(i)

    actions = _action_roles(positions, mapping, where, has, path)
    roles = [*_REQUIRED[:1], *actions, *_REQUIRED[1:], *_OPTIONAL]
    missing = [r for r in roles if r not in mapping and r in _REQUIRED and r not in positions]
    if missing:
        names = ", ".join(repr(m) for m in missing)
        plural = "s" if len(missing) > 1 else ""
        raise TransitionFileError(
            f"{where} is missing the required column{plural} {names}. {has}; map your own "
            f"names with columns={{{missing[0]!r}: 'yours'}} (CLI: --columns "
            f"{missing[0]}=yours).",
            path=path,
            column=missing[0],
        )
    return _resolve(roles, positions, mapping, where, has, path)


def _action_roles(
    positions: Mapping[str, list[int]], mapping: Mapping[str, str], where: str, has: str, path: str
) -> list[str]:
    """The action columns' roles action_0, action_1, ...: as mapped, or found in the file
    (consecutive from 0)."""
    mapped_actions = sorted(
        (k for k in mapping if _ACTION.fullmatch(k)), key=lambda k: int(k[len("action_") :])
    )
    if mapped_actions:
        return mapped_actions
    found = sorted(
        (n for n in positions if _ACTION.fullmatch(n)), key=lambda n: int(n[len("action_") :])
    )
    if not found:
        raise TransitionFileError(
            f"{where} has no action columns: it needs action_0, action_1, ... (one per "
            f"agent, consecutive from 0). {has}; map your own names with "
            "columns={'action_0': 'yours', ...} (CLI: --columns action_0=yours,...).",
            path=path,
        )
    indices = [int(n[len("action_") :]) for n in found]
    if indices != list(range(len(indices))):
        gap = min(set(range(indices[-1] + 1)) - set(indices))
        raise TransitionFileError(
            f"{where} has the action columns {', '.join(found)}: action columns must be "
            f"consecutive from action_0 (action_{gap} is missing). {has}; map your own "
            "names with columns={'action_0': 'yours', ...} (CLI: --columns "
            "action_0=yours,...).",
            path=path,
        )
    return found


def _resolve(
    roles: Sequence[str],
    positions: Mapping[str, list[int]],
    mapping: Mapping[str, str],
    where: str,
    has: str,
    path: str,
) -> list[_Col]:
    """Each role's column of the file: its mapped name or its own, present and unique, and
    no column read as two roles; optional roles the file lacks are left out."""
    cols: list[_Col] = []
    used: dict[str, str] = {}
    for role in roles:
        name = mapping.get(role, role)
        if name not in positions:
            if role in mapping:
                raise TransitionFileError(
                    f"{where} has no column {name!r} (given for {role!r} by columns=). {has}.",
                    path=path,
                    column=name,
                )
            continue  # an optional column the file does not have
        if len(positions[name]) > 1:
            at = " and ".join(str(i + 1) for i in positions[name])
            raise TransitionFileError(
                f"{where} has the column name {name!r} more than once (columns {at}); the "
                f"column read as {role!r} must have a unique name.",
                path=path,
                column=name,
            )
        if name in used:
            raise TransitionFileError(
                f"{where}: the column {name!r} would be read both as {used[name]!r} and as "
                f"{role!r}; give {role!r} its own column with columns=.",
                path=path,
                column=name,
            )
        used[name] = role
        cols.append(_Col(role, name, positions[name][0]))
    return cols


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
    ``width`` is the number of header columns.
    """

    values: dict[str, NDArray[Any]]
    missing: dict[str, NDArray[np.bool_]]
    n_rows: int
    stop: _Stop | None = None
    text: dict[str, Any] = field(default_factory=dict)
    width: int = 0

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
        return pq.ParquetFile(str(path))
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


# --------------------------------------------------------------------------- checks


def _allowed(
    col: _Col, n_states: int | None, n_actions: int | tuple[int, ...] | None
) -> tuple[str, float | None, float | None]:
    """What ``col`` may hold: (text, smallest allowed, one past the largest)."""
    role = col.role
    if role in ("state", "next_state"):
        if n_states is None:
            return "non-negative integers", 0, None
        return f"integers in [0, {n_states - 1}] (n_states={n_states})", 0, n_states
    if role == "episode":
        return "integers (episode ids)", None, None
    if role == "reward":
        return "finite numbers", None, None
    if role == "behaviour_prob":
        return "probabilities in (0, 1]", None, None
    agent = int(role[len("action_") :])
    if n_actions is None:
        return "non-negative integers", 0, None
    if isinstance(n_actions, int):
        return f"integers in [0, {n_actions - 1}] (n_actions={n_actions})", 0, n_actions
    top = n_actions[agent]
    return f"integers in [0, {top - 1}] (n_actions[{agent}]={top})", 0, top


def _bad_mask(
    col: _Col, vals: NDArray[Any], miss: NDArray[np.bool_], low: float | None, high: float | None
) -> NDArray[np.bool_]:
    bad = miss.copy()
    if col.role == "reward":
        return bad | ~np.isfinite(vals)
    if col.role == "behaviour_prob":
        return bad | ~((vals > 0) & (vals <= 1))
    if vals.dtype.kind == "f":
        with np.errstate(invalid="ignore"):
            bad |= ~np.isfinite(vals) | (vals != np.floor(vals)) | (np.abs(vals) >= _INT_LIMIT)
    if low is not None:
        bad |= vals < low
    if high is not None:
        bad |= vals >= high
    return bad


def _subject(path: str, row: int | None, line: int | None, col: _Col | None) -> str:
    out = f"Transitions file {path!r}"
    if row is not None:
        out += f", row {row + 1}" + (f" (line {line})" if line is not None else "")
    if col is not None:
        out += f", column {col.label()}"
    return out


def _got_text(text: str | None) -> str:
    if text is None:
        return "a missing value (null)"
    if not text.strip():
        return f"{text!r} (an empty cell)"
    return repr(text)


def _check_table(
    table: _Table,
    cols: list[_Col],
    *,
    path: Path,
    fmt: str,
    n_states: int | None,
    n_actions: int | tuple[int, ...] | None,
) -> None:
    """Raise a `TransitionFileError` for the first row (then column) that is not allowed."""
    p = str(path)
    first: tuple[int, int, _Col, str] | None = None
    for col in cols:
        allowed, low, high = _allowed(col, n_states, n_actions)
        vals, miss = table.values[col.role], table.missing[col.role]
        bad = np.flatnonzero(_bad_mask(col, vals, miss, low, high))
        if bad.size and (first is None or (bad[0], col.index) < first[:2]):
            first = (int(bad[0]), col.index, col, allowed)
    stop = table.stop
    if first is None and stop is None:
        if table.n_rows == 0:
            what = "a header but no data rows" if fmt == "csv" else "no rows"
            raise TransitionFileError(
                f"Transitions file {p!r} has {what}; it needs one row per transition.", path=p
            )
        return
    if first is None and stop is not None:
        _raise_parse_stop(table, stop, path, fmt, n_states, n_actions)
    if first is not None:
        _raise_bad_cell(table, first, path, fmt)


def _raise_parse_stop(
    table: _Table,
    stop: _Stop,
    path: Path,
    fmt: str,
    n_states: int | None,
    n_actions: int | tuple[int, ...] | None,
) -> None:
    """The error of a problem met while parsing: a ragged row, or a cell that is no number."""
    p, line = str(path), stop.line
    if stop.col is None:
        raise TransitionFileError(
            f"{_subject(p, stop.row, line, None)} has {stop.got} fields, but the header "
            f"has {table.width}; every row must have one field per header column.",
            path=p,
            row=stop.row + 1,
            line=line,
        )
    if fmt == "csv" and line is None:
        line, _ = _csv_locate(path, stop.row, stop.col.index)
    allowed = _allowed(stop.col, n_states, n_actions)[0]
    raise TransitionFileError(
        f"{_subject(p, stop.row, line, stop.col)} must hold {allowed}. "
        f"Got {_got_text(stop.got)} instead.",
        path=p,
        row=stop.row + 1,
        column=stop.col.name,
        line=line,
    )


def _raise_bad_cell(table: _Table, first: tuple[int, int, _Col, str], path: Path, fmt: str) -> None:
    """The error of the first cell outside what its column allows, quoting the cell."""
    p = str(path)
    row, _, col, allowed = first
    line, text = _csv_locate(path, row, col.index) if fmt == "csv" else (None, None)
    if text is not None:
        got = _got_text(text)
    elif col.role in table.text:
        got = _got_text(table.text[col.role][row].as_py())
    elif table.missing[col.role][row]:
        got = "a missing value (null)"
    else:
        got = repr(table.values[col.role][row].item())
    raise TransitionFileError(
        f"{_subject(p, row, line, col)} must hold {allowed}. Got {got} instead.",
        path=p,
        row=row + 1,
        column=col.name,
        line=line,
    )


# --------------------------------------------------------------------------- reading


def _check_readable(path: Path, where: str, fmt: str) -> None:
    p = str(path)
    if not path.exists():
        raise TransitionFileError(f"{where} does not exist.", path=p)
    if path.is_dir():
        raise TransitionFileError(f"{where} is a directory, not a file.", path=p)
    if not stat.S_ISREG(path.stat().st_mode):  # a FIFO or device would block or never end
        raise TransitionFileError(
            f"{where} is not a regular file (a FIFO, socket or device); save the log to a "
            "file first.",
            path=p,
        )
    if not os.access(path, os.R_OK):
        raise TransitionFileError(f"{where} cannot be read (permission denied).", path=p)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise TransitionFileError(f"{where} cannot be read: {exc}.", path=p) from exc
    if size == 0:
        need = {
            "csv": " it needs a header naming the columns and one row per transition.",
            "parquet": " it is not a Parquet file.",
            "npz": " it is not a dataset (.npz) file.",
        }[fmt]
        raise TransitionFileError(f"{where} is empty (0 bytes):{need}", path=p)


def _read_npz(
    path: Path,
    n_states: int | None,
    n_actions: int | tuple[int, ...] | None,
    reward_noise: str,
    where: str,
) -> Dataset:
    p = str(path)
    try:
        data = load_dataset(path)
    except (TypeError, ValueError) as exc:
        raise TransitionFileError(f"{where} is not a valid dataset: {exc}", path=p) from exc
    if n_states is not None and n_states != data.n_states:
        raise TransitionFileError(
            f"{where} holds n_states={data.n_states}, but the 'n_states' parameter of "
            f"read_transitions asks for {n_states}.",
            path=p,
        )
    if n_actions is not None:
        want = _counts_for(n_actions, data.n_agents)
        if want != data.action_shape:
            raise TransitionFileError(
                f"{where} holds action counts {data.action_shape}, but the 'n_actions' "
                f"parameter of read_transitions asks for {n_actions}.",
                path=p,
            )
    if reward_noise not in ("unknown", data.reward_noise):
        raise TransitionFileError(
            f"{where} holds rewards observed with reward_noise={data.reward_noise!r}, but the "
            f"'reward_noise' parameter of read_transitions says {reward_noise!r}.",
            path=p,
        )
    return data


def _counts_for(n_actions: int | tuple[int, ...], n_agents: int) -> tuple[int, ...]:
    if isinstance(n_actions, int):
        return (n_actions,) * n_agents
    if len(n_actions) == 1:
        return n_actions * n_agents
    return n_actions


@validate_params(
    path=_PATH,
    columns=(
        Instance(str, "a 'canonical=yours,...' string"),
        Instance(Mapping, "a mapping of canonical names to the file's"),
        NONE,
    ),
    n_states=(Int(1, MAX_STATES), NONE),
    n_actions=Checked(
        f"an int in [1, {MAX_ACTIONS}] or a non-empty sequence of them (one per agent), or None"
    ),
    reward_noise=Options(DATASET_NOISES),
    format=_FORMAT,
)
def read_transitions(
    path: str | os.PathLike[str],
    *,
    columns: str | Mapping[str, str] | None = None,
    n_states: int | None = None,
    n_actions: int | Sequence[int] | None = None,
    reward_noise: str = "unknown",
    format: str | None = None,
) -> Dataset:
    """Read logged transitions (one row each) from a CSV, Parquet or ``.npz`` file.

    Parameters
    ----------
    path : str or path-like
        ``.csv`` / ``.csv.gz``, ``.parquet`` / ``.pq`` or ``.npz`` (see `transition_format`).
    columns : str or mapping, optional
        Canonical name -> the file's column name, as a mapping or a
        ``"state=s,reward=r,..."`` string (`parse_columns`); canonical names left out are
        looked up under their own name. Other columns of the file are ignored.
    n_states : int >= 1, optional
        |S| (default: the largest state seen, plus one).
    n_actions : int or sequence of ints >= 1, optional
        |U| of every agent, or each agent's own |U_i| (a sequence of one count applies to
        every agent). Default: per agent, the largest action seen, plus one.
    reward_noise : {"unknown", "bernoulli", "gaussian", "none"}, default "unknown"
        How the rewards were observed. For ``.npz`` the file's own value is kept; a value
        other than "unknown" must agree with it.
    format : {"csv", "parquet", "npz"}, optional
        Default: from the suffix.

    Returns
    -------
    Dataset
        From `Dataset.from_arrays`: ``episode`` ids renumbered 0..E-1 in increasing order
        (one trajectory without the column), ``behaviour_prob`` NaN without the column. An
        ``.npz`` file is read by `load_dataset`, unchanged.

    Raises
    ------
    TransitionFileError
        For any problem with the file (missing, unreadable, not CSV / Parquet, empty, missing
        or duplicate columns, ragged rows, bad cells, values out of range): the message names
        the file, the 1-based data row (for CSV also the line), the column and what is
        allowed. The first offending row is reported. Nothing is ever written.
    TypeError, ValueError
        For a bad parameter (``columns`` given for ``.npz``, an unknown ``format``, ...).

    Notes
    -----
    Integer columns may be stored as integral floats (``3.0``). Cells ``""``, ``NA``,
    ``N/A``, ``NaN``, ``nan``, ``NULL`` and ``null`` are missing values, allowed nowhere.
    The row count, |S| and |U_i| are not stored in CSV or Parquet: pass ``n_states`` and
    ``n_actions`` to keep states or actions that never occur.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> tmp = tempfile.TemporaryDirectory()
    >>> log = pathlib.Path(tmp.name) / "log.csv"
    >>> _ = log.write_text("s,a,b,r,s2,note\\n0,1,0,0.5,1,x\\n1,0,2,-1.25,0,y\\n")
    >>> d = read_transitions(log, columns="state=s,action_0=a,action_1=b,reward=r,next_state=s2")
    >>> d.n_samples, d.n_states, d.action_shape, d.rewards.tolist()
    (2, 2, (2, 3), [0.5, -1.25])
    >>> _ = log.write_text("state,action_0,reward,next_state\\n0,1,0.5,1\\n1,-1,0.0,0\\n")
    >>> try:
    ...     read_transitions(log)
    ... except TransitionFileError as exc:
    ...     print(str(exc).split(", ", 1)[1])
    row 2 (line 3), column 'action_0' must hold non-negative integers. Got '-1' instead.
    >>> tmp.cleanup()
    """
    f = "read_transitions"
    p = Path(path)
    fmt = _format_of(p, format)
    mapping = parse_columns(columns)
    ns = n_states
    counts = _check_n_actions(n_actions, f)
    where = f"Transitions file {str(p)!r}"
    if fmt == "npz" and mapping:
        raise ValueError(
            f"The 'columns' parameter of {f} must be None for an .npz dataset (its fields are "
            f"named by the format). Got {columns!r} instead."
        )
    _check_readable(p, where, fmt)
    if fmt == "npz":
        return _read_npz(p, ns, counts, reward_noise, where)

    if fmt == "csv":
        _pyarrow()
        header, header_lines = _csv_header(p, where)
        cols = _layout(header, mapping, str(p))
        counts = _agent_counts(counts, cols, where, str(p))
        table = _read_csv(p, header, header_lines, cols)
    else:
        with _parquet_file(p, where) as pf:
            cols = _layout(list(pf.schema_arrow.names), mapping, str(p))
            counts = _agent_counts(counts, cols, where, str(p))
            table = _read_parquet(pf, cols, where, str(p))
    _check_table(table, cols, path=p, fmt=fmt, n_states=ns, n_actions=counts)
    return _to_dataset(table, cols, ns, counts, reward_noise, where, str(p))


def _agent_counts(
    counts: int | tuple[int, ...] | None, cols: list[_Col], where: str, path: str
) -> int | tuple[int, ...] | None:
    """``n_actions`` checked against the file's action columns (one count means all)."""
    if not isinstance(counts, tuple):
        return counts
    n_agents = sum(1 for c in cols if c.role.startswith("action_"))
    if len(counts) not in (1, n_agents):
        raise TransitionFileError(
            f"{where} has {n_agents} action columns (action_0..action_{n_agents - 1}), but the "
            f"'n_actions' parameter of read_transitions gives {len(counts)} counts {counts}.",
            path=path,
        )
    return _counts_for(counts, n_agents)


def _to_dataset(
    table: _Table,
    cols: list[_Col],
    n_states: int | None,
    n_actions: int | tuple[int, ...] | None,
    reward_noise: str,
    where: str,
    path: str,
) -> Dataset:
    v = table.values

    def ints(role: str) -> NDArray[np.int64]:
        return v[role].astype(np.int64, copy=False)

    actions = np.column_stack([ints(c.role) for c in cols if c.role.startswith("action_")])
    roles = {c.role for c in cols}
    try:
        return Dataset.from_arrays(
            ints("state"),
            actions,
            v["reward"].astype(np.float64, copy=False),
            ints("next_state"),
            n_states=n_states,
            n_actions=n_actions,
            episode=ints("episode") if "episode" in roles else None,
            behaviour_prob=v["behaviour_prob"] if "behaviour_prob" in roles else None,
            reward_noise=reward_noise,
        )
    except (TypeError, ValueError) as exc:  # every check above should make this unreachable
        raise TransitionFileError(f"{where} is not a valid dataset: {exc}", path=path) from exc


# --------------------------------------------------------------------------- writing


@validate_params(dataset=Instance(Dataset, "a Dataset"), path=_PATH, format=_FORMAT)
def write_transitions(
    dataset: Dataset, path: str | os.PathLike[str], *, format: str | None = None
) -> Path:
    """Write a dataset as one row per transition (CSV or Parquet), or as ``.npz``.

    Parameters
    ----------
    dataset : Dataset
    path : str or path-like
        Its directory must exist. ``.csv.gz`` is gzip-compressed.
    format : {"csv", "parquet", "npz"}, optional
        Default: from the suffix (`transition_format`).

    Returns
    -------
    Path
        The file written. It is written to a temporary file and renamed into place, so it is
        never left half-written.

    Notes
    -----
    The columns are ``state``, ``action_0`` .. ``action_{n-1}``, ``reward``, ``next_state``,
    ``episode`` (the dataset's ``chain``) and, if every sample has one, ``behaviour_prob``.
    Floats are written in the shortest form that reads back to the same double, so
    `read_transitions` returns exactly the values written. |S|, |U_i|, ``reward_noise`` and
    the behaviour policies are not stored in CSV or Parquet (``.npz`` keeps everything).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    >>> d = sample_transitions(generate_mmdp(3, 4, 2, rng=0), uniform_policy(2, 3, 4), 100,
    ...                        reward_noise="gaussian", rng=1)
    >>> tmp = tempfile.TemporaryDirectory()
    >>> out = write_transitions(d, pathlib.Path(tmp.name) / "log.parquet")
    >>> back = read_transitions(out, n_states=d.n_states, n_actions=d.action_shape)
    >>> bool((back.rewards == d.rewards).all()), back.action_shape
    (True, (4, 4, 4))
    >>> tmp.cleanup()
    """
    f = "write_transitions"
    p = Path(path)
    fmt = _format_of(p, format)
    if p.is_dir():
        raise ValueError(
            f"The 'path' parameter of {f} must name a file. Got the directory {str(p)!r}."
        )
    if fmt == "npz":
        return save_dataset(dataset, p)
    pa = _pyarrow()
    names = ["state", *(f"action_{i}" for i in range(dataset.n_agents)), "reward", "next_state"]
    arrays = [dataset.states, *dataset.actions.T, dataset.rewards, dataset.next_states]
    names.append("episode")
    arrays.append(dataset.chain)
    if dataset.has_behaviour_prob:
        names.append("behaviour_prob")
        arrays.append(dataset.behaviour_prob)
    table = pa.table([np.ascontiguousarray(a) for a in arrays], names=names)

    if fmt == "parquet":
        import pyarrow.parquet as pq

        def write(fh: Any) -> None:
            pq.write_table(table, fh)

    else:
        import pyarrow.csv as pacsv

        def write_csv(fh: Any) -> None:
            # The header is written by hand: pyarrow quotes column names ("state") by default.
            fh.write((",".join(names) + "\n").encode())
            pacsv.write_csv(table, fh, write_options=pacsv.WriteOptions(include_header=False))

        def write(fh: Any) -> None:
            if p.name.lower().endswith(".gz"):
                with gzip.GzipFile(fileobj=fh, mode="wb", mtime=0) as gz:
                    write_csv(gz)
            else:
                write_csv(fh)

    return atomic_write(p, write)
