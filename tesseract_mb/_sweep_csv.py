"""The output file of `run_sweep` as bytes on disk: CSV fields, lines and their safe writing.

Values become CSV fields (floats by ``repr``, no line breaks), rows become single lines; an
existing file is read without the last line a kill cut short, and lines are appended with
one fsync-ed write or the whole file rewritten atomically. Used by `tesseract_mb.sweep` only.
"""

from __future__ import annotations

import csv
import io
import numbers
import os
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

import numpy as np

from ._io import atomic_write


def _format_value(value: Any, where: str) -> str:
    """The CSV field of one value: repr for floats (it round-trips), str for the rest."""
    if value is None:
        return ""
    if isinstance(value, bool | np.bool_):
        return str(bool(value))
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))
    if isinstance(value, str):
        if "\n" in value or "\r" in value:
            # One run is one line of the file: resuming relies on it.
            raise ValueError(f"{where} must not contain a line break. Got {value!r} instead.")
        return str(value)
    raise TypeError(
        f"{where} must be a str, int, float, bool or None (it becomes a CSV field). "
        f"Got {type(value).__name__} {value!r} instead."
    )


def _check_key(key: Any, where: str) -> str:
    if not isinstance(key, str) or not key:
        raise TypeError(f"The keys of {where} must be non-empty strings. Got {key!r} instead.")
    if "\n" in key or "\r" in key:
        raise ValueError(f"The keys of {where} must not contain a line break. Got {key!r}.")
    return key


def _csv_line(fields: Iterable[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(list(fields))
    return buf.getvalue()


def _read_rows(path: Path) -> tuple[list[str] | None, list[list[str]], int | None]:
    """Header and rows of an existing output file, and its length without an incomplete line.

    A line is complete once its newline is written; anything after the last newline is what
    a killed append left behind (the third value is then the length to truncate to, else
    None), and that run is redone.
    """
    if not path.exists():
        return None, [], None
    if not path.is_file():
        raise ValueError(f"The output {str(path)!r} exists and is not a file.")
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    cut = end if end < len(data) else None
    data = data[:end]
    if not data:
        return None, [], cut
    try:
        lines = data.decode("utf-8").split("\n")[:-1]
    except UnicodeDecodeError as exc:
        raise ValueError(f"The output file {str(path)!r} is not UTF-8 text: {exc}") from exc
    parsed = [next(csv.reader([line]), []) for line in lines]
    header, rows = parsed[0], parsed[1:]
    for lineno, row in enumerate(rows, start=2):
        if len(row) != len(header):
            raise ValueError(
                f"Line {lineno} of the output file {str(path)!r} has {len(row)} fields but its "
                f"header has {len(header)}; the file was not written by run_sweep, or was edited."
            )
    return header, rows, cut


def _truncate(path: Path, length: int) -> None:
    with open(path, "r+b") as fh:
        fh.truncate(length)
        fh.flush()
        os.fsync(fh.fileno())


def _append(fh: IO[bytes], text: str) -> None:
    # One write, then flush and fsync: a run is on disk before the next one is written.
    fh.write(text.encode("utf-8"))
    fh.flush()
    os.fsync(fh.fileno())


def _rewrite(path: Path, header: list[str], rows: list[list[str]]) -> None:
    text = _csv_line(header) + "".join(_csv_line(row) for row in rows)

    def write(fh: IO[bytes]) -> None:
        fh.write(text.encode("utf-8"))
        fh.flush()
        os.fsync(fh.fileno())

    atomic_write(path, write)
