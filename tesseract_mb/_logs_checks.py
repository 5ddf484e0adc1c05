"""The checks of a parsed transitions table, and their errors.

`_check_table` raises a `TransitionFileError` for the first row (then column) holding a
value its column does not allow, or for the parse problem recorded before it, quoting the
cell. Used by `tesseract_mb.logs.read_transitions`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._logs_layout import _Col
from ._logs_tables import _csv_locate, _Stop, _Table
from .exceptions import TransitionFileError

# Integers stored as floats must convert to int64 exactly.
_INT_LIMIT = 2.0**63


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
    at = stop.row + table.offset
    if stop.col is None:
        raise TransitionFileError(
            f"{_subject(p, at, line, None)} has {stop.got} fields, but the header "
            f"has {table.width}; every row must have one field per header column.",
            path=p,
            row=at + 1,
            line=line,
        )
    if fmt == "csv" and line is None:
        line, _ = _csv_locate(path, stop.row, stop.col.index)
    allowed = _allowed(stop.col, n_states, n_actions)[0]
    raise TransitionFileError(
        f"{_subject(p, at, line, stop.col)} must hold {allowed}. "
        f"Got {_got_text(stop.got)} instead.",
        path=p,
        row=at + 1,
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
        f"{_subject(p, row + table.offset, line, col)} must hold {allowed}. Got {got} instead.",
        path=p,
        row=row + table.offset + 1,
        column=col.name,
        line=line,
    )
