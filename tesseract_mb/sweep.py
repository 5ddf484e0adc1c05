"""Parameter sweeps: a grid of configurations x seeds, run in parallel, saved as CSV rows.

`run_sweep` runs ``fn(config, seed)`` for every configuration of a grid and every
replicate ``0 .. seeds - 1``, and writes one CSV row per run: the configuration's fields, then
``replicate`` and ``seed``, then the fields the run returned. Each run's seed comes from
`run_seed`, a `numpy.random.SeedSequence` keyed by the root seed, a hash of the
configuration and the replicate, so a run's seed does not depend on the grid it belongs to, on
its position in it, or on where it runs.

The file is the sweep's state. Each finished run is appended as one complete line (one write,
flushed and ``os.fsync``-ed), so killing the sweep loses at most the runs in flight; rerunning
the same sweep reads the file, drops a last line cut short by the kill, and runs only what is
missing. When every run is done the file is rewritten, atomically, in grid order (configuration
index, then replicate), so the bytes do not depend on the order in which runs finished: a sweep
run in-process, on a 2-worker ``LocalCluster``, on an existing cluster, or in several
interrupted pieces gives the same file.

Runs execute on Dask (``dask.distributed``): a ``LocalCluster`` of single-threaded worker
processes by default, or an existing cluster reached through its scheduler address; or, with
``in_process=True``, one after another in the calling process.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from tqdm.auto import tqdm

from ._sweep_csv import (
    _append,
    _check_key,
    _csv_line,
    _format_value,
    _read_rows,
    _rewrite,
    _truncate,
)
from ._sweep_runs import (
    RunFn,  # re-exported (in __all__)
    _dask_client,
    _run_in_process,
    _run_on_dask,
    _Task,
)
from ._validation import check_choice, check_int
from .exceptions import SweepRunError

__all__ = [
    "RunFn",
    "SweepResult",
    "SweepRunError",
    "example_run",
    "run_seed",
    "run_sweep",
]

RESERVED_COLUMNS = ("replicate", "seed")
"""The columns `run_sweep` adds between a configuration's fields and a run's results."""


@dataclass(frozen=True)
class SweepResult:
    """What `run_sweep` did and the rows of its output file.

    Attributes
    ----------
    path : pathlib.Path
        The CSV file.
    rows : list of dict of str to str
        Every row of the file, in file order, as the strings written (the grid's runs in
        (configuration index, replicate) order, then any rows of the file that are not runs of
        this grid, in the order they were found).
    ran : int
        Runs executed by this call.
    skipped : int
        Runs of the grid already in the file when the call started, and not run again.
    """

    path: Path
    rows: list[dict[str, str]]
    ran: int
    skipped: int


# ---------------------------------------------------------------------- values and seeds
def _config_fields(config: Any, where: str) -> dict[str, str]:
    """A configuration's CSV fields, keyed as given; checks keys and value types."""
    if not isinstance(config, Mapping):
        raise TypeError(
            f"{where} must be a mapping of str to str, int, float, bool or None. "
            f"Got {type(config).__name__} instead."
        )
    fields = {}
    for key, value in config.items():
        _check_key(key, where)
        if key in RESERVED_COLUMNS:
            raise ValueError(
                f"{where} has the key {key!r}, which run_sweep reserves for its own column "
                f"(reserved: {', '.join(RESERVED_COLUMNS)})."
            )
        fields[key] = _format_value(value, f"{where}[{key!r}]")
    return fields


def _seed_from_fields(root_seed: int, fields: Mapping[str, str], replicate: int) -> int:
    # The configuration is identified by its CSV fields, the same identity resuming uses.
    payload = json.dumps(sorted(fields.items()), ensure_ascii=False, separators=(",", ":"))
    digest = hashlib.sha256(payload.encode("utf-8")).digest()
    hi, lo = int.from_bytes(digest[:4], "big"), int.from_bytes(digest[4:8], "big")
    ss = np.random.SeedSequence(root_seed, spawn_key=(hi, lo, replicate))
    # 63 bits, so that the column reads back as int64 (pandas, numpy) on every platform.
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def run_seed(root_seed: int, config: Mapping[str, Any], replicate: int) -> int:
    """Return the seed of one run of a sweep.

    The seed is drawn from ``numpy.random.SeedSequence(root_seed, spawn_key=(h_hi, h_lo,
    replicate))``, where ``h_hi, h_lo`` are the first two 32-bit words of the SHA-256 of the
    configuration's sorted ``(key, CSV field)`` pairs. It depends only on these three inputs:
    not on the grid the configuration belongs to, its position in it, or the process it runs in.

    Parameters
    ----------
    root_seed : int
        The sweep's root seed, in [0, inf).
    config : mapping of str to (str, int, float, bool or None)
        The configuration. Values are identified by their CSV fields (floats by ``repr``), so
        ``1`` and ``1.0`` are different configurations, and ``numpy.int64(1)`` and ``1`` the same.
    replicate : int
        The replicate index, in [0, inf).

    Returns
    -------
    int
        A seed in [0, 2**63), for ``numpy.random.default_rng``.

    Raises
    ------
    TypeError
        If ``root_seed`` or ``replicate`` is not an int, or ``config`` is not a mapping of
        strings to scalars.
    ValueError
        If ``root_seed`` or ``replicate`` is negative, or a key of ``config`` is reserved.

    Examples
    --------
    >>> from tesseract_mb.sweep import run_seed
    >>> run_seed(0, {"rank": 2, "n": 100}, 0) == run_seed(0, {"n": 100, "rank": 2}, 0)
    True
    >>> run_seed(0, {"rank": 2}, 0) != run_seed(0, {"rank": 2}, 1)
    True
    """
    root = check_int(root_seed, "root_seed", low=0, func="run_seed")
    rep = check_int(replicate, "replicate", low=0, func="run_seed")
    fields = _config_fields(config, "The 'config' parameter of run_seed")
    return _seed_from_fields(root, fields, rep)


def example_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """A small deterministic run, for examples and tests of `run_sweep`.

    Draws ``config["n"]`` (default 10) normal samples of scale ``config["scale"]`` (default
    1.0) from ``numpy.random.default_rng(seed)``.

    Parameters
    ----------
    config : dict
        Optional keys ``"n"`` (int >= 1) and ``"scale"`` (float); other keys are ignored.
    seed : int
        The run's seed.

    Returns
    -------
    dict
        ``{"mean": float, "std": float, "max": float}`` of the samples.

    Examples
    --------
    >>> from tesseract_mb.sweep import example_run
    >>> example_run({"n": 5}, 0) == example_run({"n": 5}, 0)
    True
    """
    rng = np.random.default_rng(seed)
    x = float(config.get("scale", 1.0)) * rng.standard_normal(int(config.get("n", 10)))
    return {"mean": float(x.mean()), "std": float(x.std()), "max": float(x.max())}


# ---------------------------------------------------------------------- the CSV file
def _check_header(header: list[str], config_keys: list[str], path: Path) -> list[str]:
    """Check an existing file's header against the sweep's; return its result columns."""
    prefix = [*config_keys, *RESERVED_COLUMNS]
    result_columns = header[len(prefix) :]
    if (
        header[: len(prefix)] == prefix
        and not set(result_columns) & set(prefix)
        and len(set(result_columns)) == len(result_columns)
    ):
        return result_columns
    if "replicate" in header:
        file_keys = header[: header.index("replicate")]
        what = f"its configuration columns are {file_keys} but the configs have keys {config_keys}"
        if sorted(file_keys) == sorted(config_keys):
            what += " (the same keys in another order)"
    else:
        what = f"it has no {RESERVED_COLUMNS[0]!r} column"
    raise ValueError(
        f"The output file {str(path)!r} is not a file of this sweep: {what}. Its header is "
        f"{header}; this sweep writes {prefix} followed by the result fields. Use another "
        "output file, or the configs that wrote this one."
    )


def _result_fields(result: Any, columns: list[str] | None, task: _Task) -> dict[str, str]:
    where = f"the result of the run of {task.describe()}"
    if not isinstance(result, Mapping):
        raise TypeError(
            f"The function must return a dict of result fields; {where} is a "
            f"{type(result).__name__}."
        )
    fields = {
        _check_key(k, where): _format_value(v, f"Field {k!r} of {where}") for k, v in result.items()
    }
    if columns is not None and sorted(fields) != columns:
        missing = [c for c in columns if c not in fields]
        extra = sorted(k for k in fields if k not in columns)
        raise ValueError(
            f"Every run must return the same fields, but {where} has the fields "
            f"{sorted(fields)} and the file's result columns are {columns} (missing {missing}, "
            f"unexpected {extra})."
        )
    return fields


# ---------------------------------------------------------------------- the sweep
def _check_configs(configs: Any) -> tuple[list[str], list[dict[str, Any]], list[dict[str, str]]]:
    """The grid's keys (first config's order), configurations and CSV fields, all checked."""
    if isinstance(configs, str | bytes | Mapping) or not isinstance(configs, Sequence):
        raise TypeError(
            "The 'configs' parameter of run_sweep must be a sequence of mappings (one per "
            f"configuration). Got {type(configs).__name__} instead."
        )
    if len(configs) == 0:
        raise ValueError(
            "The 'configs' parameter of run_sweep must hold at least one configuration. "
            "Got an empty sequence instead."
        )
    keys: list[str] = []
    seen: dict[tuple[str, ...], int] = {}
    plain, fields = [], []
    for i, config in enumerate(configs):
        f = _config_fields(config, f"configs[{i}]")
        if i == 0:
            keys = list(f)
        elif set(f) != set(keys):
            raise ValueError(
                f"configs[{i}] has the keys {sorted(f)} but configs[0] has {sorted(keys)}; every "
                "configuration of a sweep must have the same keys."
            )
        ident = tuple(f[k] for k in keys)
        if ident in seen:
            raise ValueError(
                f"configs[{i}] is the same configuration as configs[{seen[ident]}] (as CSV "
                f"fields: {dict(zip(keys, ident, strict=True))}); each must appear once."
            )
        seen[ident] = i
        plain.append(dict(config))
        fields.append(f)
    return keys, plain, fields


def _check_output(output: Any) -> Path:
    if not isinstance(output, str | os.PathLike):
        raise TypeError(
            "The 'output' parameter of run_sweep must be a path (str or os.PathLike). "
            f"Got {type(output).__name__} instead."
        )
    path = Path(output)
    if not path.parent.is_dir():
        raise ValueError(
            f"The 'output' parameter of run_sweep must be a file in an existing directory. "
            f"The directory {str(path.parent)!r} does not exist."
        )
    return path


def run_sweep(
    fn: RunFn,
    configs: Sequence[Mapping[str, Any]],
    *,
    seeds: int,
    output: str | os.PathLike[str],
    root_seed: int = 0,
    scheduler: str | None = None,
    workers: int = 2,
    in_process: bool = False,
    progress: bool = True,
    foreign: str = "keep",
) -> SweepResult:
    """Run ``fn`` on every configuration x replicate and save one CSV row per run; resumable.

    Every run ``fn(config, seed)`` is independent, with ``seed = run_seed(root_seed, config,
    replicate)`` for ``replicate = 0 .. seeds - 1``. Its row is the configuration's fields, then
    ``replicate`` and ``seed``, then the result's fields. Columns: the configuration keys in the
    order of ``configs[0]``, ``replicate``, ``seed``, then the result keys sorted by name (so the
    header does not depend on which run finished first). Fields: floats as ``repr`` (they read
    back to the same float), ints and strings as they are, bools as ``True`` / ``False``, None
    as an empty field.

    Runs of the grid already in ``output`` are skipped; each finished run is appended at once
    (one write, flush, fsync), so an interrupted sweep rerun with the same arguments completes
    without redoing or losing runs. When all runs are done the file is rewritten atomically (a
    temporary file in the same directory, then ``os.replace``) in (configuration index,
    replicate) order, so that the file's bytes depend only on the sweep, not on where, in what
    order or in how many pieces it ran.

    Parameters
    ----------
    fn : callable
        ``fn(config, seed) -> dict`` of result fields (str keys; str, int, float, bool or None
        values), the same keys for every run. It gets a copy of the configuration as a dict.
        For Dask it must be picklable: a function defined at the top level of an importable
        module.
    configs : sequence of mappings
        The configurations, at least one, all with the same keys (str, not ``"replicate"`` or
        ``"seed"``) and scalar values (str, int, float, bool or None), distinct as CSV fields.
    seeds : int
        Replicates per configuration, in [1, inf).
    output : str or os.PathLike
        The CSV file, in an existing directory. If it exists it must have been written by this
        sweep (same configuration keys; same root seed): its runs are kept and not rerun, and
        rows that are not runs of this grid are kept after the grid's rows.
    root_seed : int, default 0
        Root of every run's seed, in [0, inf).
    scheduler : str or None, default None
        Address of an existing Dask scheduler (``"tcp://host:port"``). None starts a
        ``LocalCluster`` of ``workers`` single-threaded processes for the sweep (with
        ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` set to 1 in them)
        and closes it at the end. An existing cluster's workers keep their own environment and
        must be able to import ``fn``'s module.
    workers : int, default 2
        Worker processes of the ``LocalCluster``, in [1, inf); unused with ``scheduler`` or
        ``in_process``.
    in_process : bool, default False
        Run in the calling process, one run after another, without Dask.
    progress : bool, default True
        Show a progress bar on stderr (only when stderr is a terminal).
    foreign : {"keep", "error"}, default "keep"
        What to do with rows of ``output`` that are not runs of this grid: keep them after
        the grid's rows, or refuse the file (for outputs that must hold exactly this sweep,
        such as an experiment's figure data).

    Returns
    -------
    SweepResult
        The file's path and rows, the number of runs executed and skipped.

    Raises
    ------
    TypeError
        If a parameter has the wrong type, or a configuration or a result has a key or value
        of the wrong type.
    ValueError
        If ``seeds`` or ``workers`` is below 1, ``root_seed`` negative, ``configs`` empty,
        with different keys or a repeated configuration, both ``in_process`` and ``scheduler``
        are given, or ``output`` belongs to another sweep (its header differs; a run's seed
        differs, i.e. another ``root_seed``; a run appears twice); or if a run's result
        fields differ from the others'.
    SweepRunError
        If a run raises: the sweep stops, the rows already written stay (rerun to resume), and
        the message names the configuration, replicate and seed; the run's exception is the
        ``__cause__``.
    OSError
        If the scheduler cannot be reached.

    Notes
    -----
    Only runs in flight are lost when the sweep is killed; rows are fsync-ed, the final
    rewrite is atomic. One sweep at a time may write a given file. The ``LocalCluster``'s
    workers are spawned processes, which import the calling script's ``__main__`` module: a
    script that starts a sweep must do it under ``if __name__ == "__main__":``.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> from tesseract_mb.sweep import example_run, run_sweep
    >>> configs = [{"n": 10, "scale": 1.0}, {"n": 100, "scale": 2.0}]
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     out = pathlib.Path(tmp) / "sweep.csv"
    ...     first = run_sweep(example_run, configs, seeds=3, output=out, in_process=True)
    ...     again = run_sweep(example_run, configs, seeds=3, output=out, in_process=True)
    >>> first.ran, first.skipped, again.ran, again.skipped
    (6, 0, 0, 6)
    >>> list(first.rows[0])
    ['n', 'scale', 'replicate', 'seed', 'max', 'mean', 'std']
    >>> first.rows == again.rows
    True
    """
    if not callable(fn):
        raise TypeError(
            f"The 'fn' parameter of run_sweep must be callable. Got {type(fn).__name__} instead."
        )
    keys, plain, fields = _check_configs(configs)
    n_seeds = check_int(seeds, "seeds", low=1, func="run_sweep")
    root = check_int(root_seed, "root_seed", low=0, func="run_sweep")
    n_workers = check_int(workers, "workers", low=1, func="run_sweep")
    _check_scheduler(scheduler, in_process)
    foreign = check_choice(foreign, "foreign", ("keep", "error"), func="run_sweep")
    path = _check_output(output)

    tasks = [
        _Task(i, r, _seed_from_fields(root, fields[i], r), plain[i], [fields[i][k] for k in keys])
        for i in range(len(plain))
        for r in range(n_seeds)
    ]
    state = _load(path, keys, tasks, root)
    if state.others and foreign == "error":
        raise ValueError(
            f"The output file {str(path)!r} holds {len(state.others)} rows that are not runs "
            "of this sweep (another grid, seed or number of seeds); use another output file, "
            "or remove this one."
        )
    pending = [t for t in tasks if (t.index, t.replicate) not in state.done]
    skipped = len(tasks) - len(pending)
    if pending:
        where = None if in_process else (scheduler, n_workers)
        _run_pending(fn, pending, where, path, state, keys, (skipped, len(tasks), progress))
    header = [*keys, *RESERVED_COLUMNS, *(state.result_columns or [])]
    ordered = [state.done[t.index, t.replicate] for t in tasks] + state.others
    _rewrite(path, header, ordered)
    return SweepResult(
        path=path,
        rows=[dict(zip(header, row, strict=True)) for row in ordered],
        ran=len(pending),
        skipped=skipped,
    )


def _check_scheduler(scheduler: Any, in_process: bool) -> None:
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler):
        raise TypeError(
            "The 'scheduler' parameter of run_sweep must be a scheduler address (a non-empty "
            f"str, e.g. 'tcp://127.0.0.1:8786') or None. Got {scheduler!r} instead."
        )
    if in_process and scheduler is not None:
        raise ValueError(
            "The 'scheduler' parameter of run_sweep must be None with in_process=True. "
            f"Got {scheduler!r} instead."
        )


def _run_pending(
    fn: Callable[..., Any],
    pending: list[_Task],
    where: tuple[str | None, int] | None,
    path: Path,
    state: _FileState,
    keys: list[str],
    bar_counts: tuple[int, int, bool],
) -> None:
    """Run the pending tasks (in this process if ``where`` is None, else on Dask at
    (scheduler, workers)), appending each row to ``path`` as its run finishes."""
    skipped, total, progress = bar_counts
    with contextlib.ExitStack() as stack:
        if where is None:
            runs = _run_in_process(fn, pending)
        else:
            client = stack.enter_context(_dask_client(*where))
            runs = _run_on_dask(client, fn, pending)
        bar = stack.enter_context(
            tqdm(
                total=total,
                initial=skipped,
                desc="sweep",
                unit="run",
                file=sys.stderr,
                disable=not progress or not sys.stderr.isatty(),
            )
        )
        if state.cut is not None:  # only now: a file refused above is left as it was
            _truncate(path, state.cut)
        fh = stack.enter_context(open(path, "ab"))
        for task, result in runs:
            _append_run(fh, state, keys, task, result)
            bar.update(1)


@dataclass
class _FileState:
    """What the output file holds: its result columns (None before the first row), the rows
    of the grid's runs by (configuration index, replicate), and rows of other runs."""

    result_columns: list[str] | None
    done: dict[tuple[int, int], list[str]]
    others: list[list[str]]
    cut: int | None  # length of the file without a last line cut short, if it has one


def _load(path: Path, keys: list[str], tasks: list[_Task], root_seed: int) -> _FileState:
    """Read the runs already in the output file and check that they belong to this sweep."""
    header, rows, cut = _read_rows(path)
    columns = None if header is None else _check_header(header, keys, path)
    state = _FileState(columns, {}, [], cut)
    position = {(*t.fields, str(t.replicate)): t for t in tasks}
    seen: dict[tuple[str, ...], int] = {}
    for lineno, row in enumerate(rows, start=2):
        ident = (*row[: len(keys)], row[len(keys)])
        if ident in seen:
            raise ValueError(
                f"Line {lineno} of the output file {str(path)!r} repeats the run of line "
                f"{seen[ident]} ({dict(zip([*keys, 'replicate'], ident, strict=True))}); the "
                "file was written by two sweeps at once, or edited."
            )
        seen[ident] = lineno
        task = position.get(ident)
        if task is None:
            state.others.append(row)
        elif row[len(keys) + 1] != str(task.seed):
            raise ValueError(
                f"Line {lineno} of the output file {str(path)!r} has the seed "
                f"{row[len(keys) + 1]} for configs[{task.index}], replicate {task.replicate}, "
                f"but root_seed={root_seed} gives {task.seed}: the file was written with another "
                "root_seed. Use another output file, or the root_seed that wrote this one."
            )
        else:
            state.done[task.index, task.replicate] = row
    return state


def _append_run(
    fh: IO[bytes], state: _FileState, keys: list[str], task: _Task, result: Any
) -> None:
    """Append one finished run's row (with the header before the file's first row)."""
    got = _result_fields(result, state.result_columns, task)
    prefix = ""
    if state.result_columns is None:
        clash = sorted(set(got) & {*keys, *RESERVED_COLUMNS})
        if clash:
            raise ValueError(
                f"The result of the run of {task.describe()} has the fields {clash}, which are "
                f"configuration keys or columns run_sweep reserves ({', '.join(RESERVED_COLUMNS)})."
            )
        state.result_columns = sorted(got)
        prefix = _csv_line([*keys, *RESERVED_COLUMNS, *state.result_columns])
    row = [*task.fields, str(task.replicate), str(task.seed)]
    row += [got[c] for c in state.result_columns]
    _append(fh, prefix + _csv_line(row))
    state.done[task.index, task.replicate] = row
