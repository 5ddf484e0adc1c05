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

import gzip
import numbers
import os
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._io import atomic_write
from ._logs_checks import _check_table
from ._logs_layout import _ACTION, _Col, _layout
from ._logs_tables import _csv_header, _parquet_file, _pyarrow, _read_csv, _read_parquet, _Table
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
