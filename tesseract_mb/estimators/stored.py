"""Groupings kept on disk: each state's per-(s, u) sums in ``.npy`` files, read when used.

The grouping of a large log grows with its distinct (s, u) pairs, 8 (n + 1 + |S|) + 32
bytes each (`tesseract_mb.estimators.observations`), and a fit holds its training and
held-out parts while it fits every state. `spill` writes a grouping's states to a
directory and returns an `Observations` of `StoredStateObservations`: each array is read
from its file whenever an estimator asks for it, and let go when the estimator is done with
it, so a fit holds the arrays of the states it is fitting (as many as its threads) and not
those of every state. `merge_ranges` merges one state's parts a range of joint actions at
a time (reading only those rows of stored parts, `StoredStateObservations.rows`), writing
each range as a segment of the merged state's files, so a merge holds `MERGE_ROWS` rows
whatever the size of the state; `merge_spilled` merges stored groupings a state at a time
with it, and `Spiller` gives a streamed pass's merges to the disk.

The files hold plain arrays (``np.save``; read with ``allow_pickle=False``). They are the
caller's to remove: ``fit`` keeps them in a temporary directory removed when it exits.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..sparse import row_keys
from .observations import (
    Observations,
    StateObservations,
    _check_parts,
    _merge_state,
    _size,
    merge_taking,
)

__all__ = [
    "MERGE_ROWS",
    "SPILL_PAIRS",
    "Spiller",
    "StoredStateObservations",
    "merge_ranges",
    "merge_spilled",
    "spill",
    "array_rows",
    "spill_state",
    "state_keys",
    "state_rows",
]

#: Merges of a streamed pass with more (s, u) pairs than this go to files as runs
#: (`Spiller`): 2^17 pairs are 16 MiB of grouped sums at n = 6, |S| = 5. Each pair is
#: written and read once whatever the threshold, so a low one costs little time: the pass
#: of the 2 x 10^7-row log of benchmarks/bench_fit_scale.py (``fit --method tabular
#: --chunk-rows 200000``) took 38.6 s at 2^18, 35.9 s at 2^19, 34.9 s at 2^20 and 34.1 s
#: at 2^21 (one run each, on a noisy machine, when the runs' files were read through maps);
#: with plain reads, 24.0 s at 2^18 and 25.5 s at 2^17, whose pass peaked 17 MiB lower
#: (455 against 472 MiB: the binary counter's in-memory parts of the held-out split).
SPILL_PAIRS = 2**17

#: Rows (of all the parts together) that `merge_ranges` merges at once: one state's parts
#: are merged a range of joint actions at a time, so a merge holds O(MERGE_ROWS) rows
#: whatever the size of the state (2^17 rows: about 16 MiB of sums at n = 6, |S| = 5).
MERGE_ROWS = 2**17

#: The arrays of a `StateObservations`, each kept in a file of its own (None ones are not).
_ARRAYS = (
    "coords",
    "counts",
    "reward_sum",
    "reward_sq_sum",
    "next_counts",
    "inv_prob_sum",
    "reward_ipw_sum",
    "next_ipw_sum",
)


class _Stored:
    """An array of a `StoredStateObservations`: read from its file on every access (None
    if the grouping did not keep it)."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        return obj._load(self.name) if self.name in obj._names else None


class StoredStateObservations(StateObservations):
    """A `StateObservations` whose arrays live in ``.npy`` files (`spill_state`).

    It is a `StateObservations` to every estimator; each array attribute (``coords``,
    ``counts``, the sums) reads its file when accessed, so nothing is held between
    accesses. ``n_distinct`` and ``n_samples`` are kept, and ``owner`` (e.g. the
    `tempfile.TemporaryDirectory` holding the files) as long as the state is.
    """

    coords = _Stored()
    counts = _Stored()
    reward_sum = _Stored()
    reward_sq_sum = _Stored()
    next_counts = _Stored()
    inv_prob_sum = _Stored()
    reward_ipw_sum = _Stored()
    next_ipw_sum = _Stored()

    def __init__(  # not the dataclass's: the fields are files here
        self,
        directory: Path,
        state: int,
        shape: tuple[int, ...],
        names: tuple[str, ...],
        residual_names: tuple[str, ...],
        n_distinct: int,
        n_samples: int,
        owner: Any = None,
        segments: tuple[int, ...] | None = None,
    ) -> None:
        for key, value in (
            ("_owner", owner),  # what keeps the files (a temporary directory) alive
            ("_dir", Path(directory)),
            ("state", int(state)),
            ("shape", tuple(int(u) for u in shape)),
            ("_names", frozenset(names)),
            ("_residual_names", frozenset(residual_names)),
            ("_n_distinct", int(n_distinct)),
            ("_n_samples", int(n_samples)),
            # Rows of each segment file (``name.K.npy``) of a range merge; None: one file.
            ("_segments", None if segments is None else tuple(int(r) for r in segments)),
        ):
            object.__setattr__(self, key, value)  # the parent dataclass is frozen

    def __repr__(self) -> str:
        return (
            f"StoredStateObservations(state={self.state}, shape={self.shape}, "
            f"n_distinct={self._n_distinct}, directory={str(self._dir)!r})"
        )

    @property
    def n_distinct(self) -> int:  # kept: the parent's reads the whole coords file
        return self._n_distinct  # type: ignore[no-any-return]

    @property
    def n_samples(self) -> int:  # kept: the parent's reads the whole counts file
        return self._n_samples  # type: ignore[no-any-return]

    def _load(self, name: str) -> NDArray[Any]:
        if self._segments is None:
            return np.load(self._dir / f"{name}.npy", allow_pickle=False)
        return self.rows_of(name, 0, self._n_distinct)

    def rows(self, lo: int, hi: int) -> StateObservations:
        """Rows [lo, hi) in memory, read from the files that hold them."""
        arrays = {n: self.rows_of(n, lo, hi) if n in self._names else None for n in _ARRAYS}
        residuals = {k: self.rows_of(f"residual_{k}", lo, hi) for k in self._residual_names}
        return StateObservations(
            state=self.state, shape=self.shape, residuals=residuals or None, **arrays
        )

    def rows_of(self, name: str, lo: int, hi: int) -> NDArray[Any]:
        """Rows [lo, hi) of one array (or residual: zeros where a file did not keep it),
        read into memory with plain reads of its files.

        Not through a map: mapping a file brings whole folios of its page cache into the
        process around every read (hundreds of KiB on ext4), and a merge reading a range
        of each of many runs' files held the pages of them all (300 MiB at 2 x 10^7 rows).
        """
        if self._segments is None:
            spans, files = [(0, self._n_distinct)], [f"{name}.npy"]
        else:
            spans = _spans(self._segments)
            files = [f"{name}.{k}.npy" for k in range(len(spans))]
        out = [
            self._read(file, max(lo - a, 0), min(hi, b) - a)
            for file, (a, b) in zip(files, spans, strict=True)
            if a < hi and b > lo
        ]
        if len(out) == 1:
            return out[0]
        return np.concatenate(out) if out else self._read(files[0], 0, 0)

    def _read(self, file: str, lo: int, hi: int) -> NDArray[Any]:
        """Rows [lo, hi) of one file (of a residual it did not keep: zeros shaped as its
        sum's)."""
        path = self._dir / file
        if file.startswith("residual_") and not path.exists():
            return np.zeros_like(self._read(file[9:], lo, hi))
        headers = self.__dict__.get("_headers")
        head = None if headers is None else headers.get(path)
        if head is None:
            head = _npy_header(path)
            if headers is not None:
                headers[path] = head
        offset, shape, dtype = head
        out = np.empty((hi - lo, *shape[1:]), dtype=dtype)
        if out.size:
            with open(path, "rb") as f:
                f.seek(offset + lo * (out.nbytes // out.shape[0]))
                got = f.readinto(memoryview(out.reshape(-1).view(np.uint8)))
            if got != out.nbytes:
                raise ValueError(f"{str(path)!r} ends before row {hi} of {shape[0]}.")
        return out

    @contextlib.contextmanager
    def reading(self) -> Iterator[StoredStateObservations]:
        """Within the block, each file's header is parsed once (a range merge reads many
        ranges of many runs: parsing every header per range would cost more than the
        reading)."""
        object.__setattr__(self, "_headers", {})
        try:
            yield self
        finally:
            object.__setattr__(self, "_headers", None)

    @property
    def residuals(self) -> dict[str, NDArray[np.float64]] | None:  # type: ignore[override]
        """Every kept residual, read from its file (None if none was kept)."""
        if not self._residual_names:
            return None
        return {k: self._load(f"residual_{k}") for k in sorted(self._residual_names)}

    def residual(self, name: str) -> NDArray[np.float64]:
        """The residual of the float sum ``name``: its file only (zeros if none was kept)."""
        if name not in self._names:
            self.require_ipw(f"residual({name!r})")
        if name in self._residual_names:
            return self._load(f"residual_{name}")
        return np.zeros_like(self._load(name))

    @property
    def has_ipw(self) -> bool:
        return "inv_prob_sum" in self._names

    def keys(self) -> NDArray[Any]:
        """`tesseract_mb.sparse.row_keys` of the joint actions (sorted), read a piece of
        rows at a time: the (m, n) coords are never held whole."""
        return np.concatenate(
            [row_keys(self.rows_of("coords", lo, lo + MERGE_ROWS), self.shape)
             for lo in range(0, max(self._n_distinct, 1), MERGE_ROWS)]
        )  # fmt: skip


def spill_state(
    obs: StateObservations, directory: Path, owner: Any = None
) -> StoredStateObservations:
    """Write one state's grouping to ``directory`` (created; it must not hold another);
    ``owner`` is kept alive by the stored state (`StoredStateObservations`)."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=False)
    except FileExistsError:
        raise ValueError(
            f"The 'directory' parameter of spill_state must not exist yet (a grouping is "
            f"never written over another); {str(directory)!r} does."
        ) from None
    names = []
    for name in _ARRAYS:
        value = getattr(obs, name)
        if value is not None:
            np.save(directory / f"{name}.npy", np.ascontiguousarray(value))
            names.append(name)
    kept = obs.residuals or {}
    for name, res in kept.items():
        np.save(directory / f"residual_{name}.npy", np.ascontiguousarray(res))
    return StoredStateObservations(
        directory,
        obs.state,
        obs.shape,
        tuple(names),
        tuple(kept),
        obs.n_distinct,
        obs.n_samples,
        owner,
    )


def spill(obs: Observations, directory: Path, owner: Any = None) -> Observations:
    """``obs`` with every state written under ``directory`` (`spill_state`, one
    subdirectory per state): the same grouping, read from the files when used."""
    directory = Path(directory)
    states = tuple(spill_state(o, directory / f"state-{o.state}", owner) for o in obs.states)
    return Observations(states, obs.n_states, obs.n_agents, obs.n_actions, obs.action_shape)


def merge_spilled(
    parts: list[Observations], directory: Path, owner: Any = None, *, drop: bool = False
) -> Observations:
    """`tesseract_mb.estimators.observations.merge_taking` of ``parts`` (which it empties),
    each merged state written under ``directory`` before the next state's parts are read:
    it holds one state's parts and merge at a time, whether the parts are in memory or
    stored (`spill`; each stored state is read once). ``drop`` removes the stored parts'
    files once their state is merged (the caller must hold no other reference to them)."""
    _check_parts(parts, "merge_spilled")
    first = parts[0]
    sizes = (first.n_states, first.n_agents, first.n_actions, first.action_shape)
    per_state: list[Sequence[StateObservations]] = [
        [p.states[s] for p in parts] for s in range(sizes[0])
    ]
    parts.clear()
    directory = Path(directory)
    merged = []
    for s in range(sizes[0]):
        here = _unrun(per_state[s])
        per_state[s] = []
        merged.append(merge_ranges(here, directory / f"state-{s}", owner))
        if drop:
            _remove([o for o in here if isinstance(o, StoredStateObservations)], merged[-1])
    return Observations(tuple(merged), *sizes)


def merge_ranges(
    parts: Sequence[StateObservations], directory: Path, owner: Any = None
) -> StoredStateObservations:
    """One state's parts (in memory or stored) merged and written to ``directory``, a range
    of joint actions at a time.

    The parts' rows are sorted by joint action; cut points taken from the largest part's
    keys split them into ranges of about `MERGE_ROWS` rows in all, and each range of every
    part is read (rows only: `StoredStateObservations.rows`), merged (`_merge_state`) and
    written as one segment of the result's files. A joint action lies in one range of every
    part, so the segments together are the merge of the whole parts, to the last bit (the
    merged sums are exact, `_exact_sums.py`): only a range is held at a time.
    """
    parts = list(parts)
    total = sum(p.n_distinct for p in parts)
    if len(parts) == 1 and isinstance(parts[0], StoredStateObservations):
        return parts[0]  # nothing to merge
    if total <= MERGE_ROWS:  # one range: as one merge in memory
        loaded = [_read(p) for p in parts]
        return spill_state(_merge_state(loaded) if len(loaded) > 1 else loaded[0], directory, owner)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=False)
    big = max(parts, key=lambda p: p.n_distinct)
    keys = state_keys(big)
    n_ranges = -(-total // MERGE_ROWS)
    bounds = np.unique(keys[(np.arange(1, n_ranges) * keys.shape[0]) // n_ranges])
    del keys
    cuts = []
    for p in parts:  # each part's rows before every bound
        cuts.append(np.r_[0, np.searchsorted(state_keys(p), bounds, side="left"), p.n_distinct])
    with contextlib.ExitStack() as stack:  # each stored part's headers parsed once
        for p in parts:
            if isinstance(p, StoredStateObservations):
                stack.enter_context(p.reading())
        segments, names, kept, n_samples = _write_ranges(parts, cuts, directory)
    first = parts[0]
    return StoredStateObservations(
        directory,
        first.state,
        first.shape,
        names,
        kept,
        sum(segments),
        n_samples,
        owner,
        tuple(segments),
    )


def _write_ranges(
    parts: list[StateObservations], cuts: list[NDArray[np.intp]], directory: Path
) -> tuple[list[int], tuple[str, ...], tuple[str, ...], int]:
    """`merge_ranges`' loop: each range of the parts merged and written as a segment; the
    segments' rows, the arrays and residuals written, and the samples."""
    segments: list[int] = []
    names: list[str] = []
    kept: set[str] = set()
    n_samples = 0
    for r in range(cuts[0].shape[0] - 1):
        pieces = [state_rows(p, int(c[r]), int(c[r + 1])) for p, c in zip(parts, cuts, strict=True)]
        pieces = [q for q in pieces if q.n_distinct] or pieces[:1]
        merged = _merge_state(pieces) if len(pieces) > 1 else pieces[0]
        del pieces
        if merged.n_distinct == 0 and segments:
            continue
        k = len(segments)
        names = [n for n in _ARRAYS if getattr(merged, n) is not None]
        for n in names:
            np.save(directory / f"{n}.{k}.npy", np.ascontiguousarray(getattr(merged, n)))
        for n, res in (merged.residuals or {}).items():
            np.save(directory / f"residual_{n}.{k}.npy", np.ascontiguousarray(res))
            kept.add(n)
        segments.append(merged.n_distinct)
        n_samples += merged.n_samples
        del merged
    return segments, tuple(names), tuple(sorted(kept)), n_samples


def _npy_header(path: Path) -> tuple[int, tuple[int, ...], np.dtype[Any]]:
    """Where the data of a ``.npy`` file (C order, as ``np.save`` writes them) start, and
    their shape and dtype."""
    fmt = np.lib.format
    with open(path, "rb") as f:
        version = fmt.read_magic(f)
        read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, fortran, dtype = read(f)
        if fortran or dtype.hasobject:
            raise ValueError(f"{str(path)!r} does not hold a C-order array of numbers.")
        return f.tell(), shape, dtype


def state_keys(obs: StateObservations) -> NDArray[Any]:
    """`tesseract_mb.sparse.row_keys` of a state's joint actions (ascending: a grouping's
    rows are sorted by joint action), read a piece at a time if stored."""
    if isinstance(obs, StoredStateObservations):
        return obs.keys()
    return row_keys(obs.coords, obs.shape)


def array_rows(obs: StateObservations, name: str, lo: int, hi: int) -> NDArray[Any]:
    """Rows [lo, hi) of one array of a state's grouping (read from its files if stored)."""
    return obs.rows_of(name, lo, hi)


def state_rows(obs: StateObservations, lo: int, hi: int) -> StateObservations:
    """Rows [lo, hi) of a state's grouping, in memory (read from its files if stored)."""
    if isinstance(obs, StoredStateObservations):
        return obs.rows(lo, hi)
    arrays = {n: None if getattr(obs, n) is None else getattr(obs, n)[lo:hi] for n in _ARRAYS}
    residuals = {k: v[lo:hi] for k, v in (obs.residuals or {}).items()} or None
    return StateObservations(state=obs.state, shape=obs.shape, residuals=residuals, **arrays)


def _spans(rows: tuple[int, ...]) -> list[tuple[int, int]]:
    """(first, stop) row of each segment."""
    stops = np.cumsum(rows).tolist()
    return list(zip([0, *stops[:-1]], stops, strict=True))


def _read(obs: StateObservations) -> StateObservations:
    """A stored state read into memory, every array once (an in-memory one: itself)."""
    if not isinstance(obs, StoredStateObservations):
        return obs
    arrays = {name: getattr(obs, name) for name in _ARRAYS}
    return StateObservations(state=obs.state, shape=obs.shape, residuals=obs.residuals, **arrays)


def _remove(stored: list[StoredStateObservations], keep: Any = None) -> None:
    """Remove the files of stored states (but ``keep``'s), and their part directories
    once empty."""
    stored = [st for st in stored if st is not keep]
    for st in stored:
        shutil.rmtree(st._dir)
    for parent in {st._dir.parent for st in stored}:
        if parent.exists() and not any(parent.iterdir()):
            parent.rmdir()


class _Runs(StateObservations):
    """One state's parts of a streamed pass, written to files and not merged yet: `Spiller`
    merges them once, at the end of the pass (`merge_ranges`)."""

    def __init__(self, parts: list[StoredStateObservations]) -> None:  # not the dataclass's
        object.__setattr__(self, "parts", parts)
        object.__setattr__(self, "state", parts[0].state)
        object.__setattr__(self, "shape", parts[0].shape)

    def __repr__(self) -> str:
        return f"_Runs(state={self.state}, parts={len(self.parts)})"

    @property
    def n_distinct(self) -> int:  # what the binary counter weighs parts by
        return sum(p.n_distinct for p in self.parts)

    @property
    def n_samples(self) -> int:
        return sum(p.n_samples for p in self.parts)


def _unrun(states: Sequence[StateObservations]) -> list[StateObservations]:
    """The parts, with every `_Runs` replaced by its stored parts."""
    return [q for st in states for q in (st.parts if isinstance(st, _Runs) else [st])]


class Spiller:
    """Where the merges of a streamed pass go (`tesseract_mb.estimators.streaming.group_split`).

    ``merge`` (`merge_taking`'s signature) merges small in-memory parts in memory; a merge
    of more than ``threshold`` (default `SPILL_PAIRS`) (s, u) pairs, or with parts on disk,
    merges nothing: it writes its in-memory parts to new directories under ``directory``
    as they are and keeps every state's parts as runs (`_Runs`). `stored`, at the end of
    the pass, merges each state's runs once, a range of joint actions at a time
    (`merge_ranges`), and removes their files. The binary counter of the pass so holds its
    small parts in memory, the disk its large ones, and every pair is written to and read
    from the disk once. The merged values are those of `merge_taking` (the sums are exact),
    so where a part lives never changes a sum.
    """

    def __init__(self, directory: Path, owner: Any = None, threshold: int | None = None) -> None:
        self._dir, self._owner = Path(directory), owner
        self.threshold = SPILL_PAIRS if threshold is None else int(threshold)
        if self.threshold < 0:
            raise ValueError(
                f"The 'threshold' parameter of Spiller must be a number of (s, u) pairs >= 0 "
                f"(0 writes every merge to files). Got {threshold!r}."
            )
        self._made = 0

    def _next(self) -> Path:
        self._made += 1
        return self._dir / f"part-{self._made}"

    def merge(self, parts: list[Observations]) -> Observations:
        if len(parts) == 1:
            return parts.pop()
        on_disk = any(
            isinstance(st, StoredStateObservations | _Runs) for p in parts for st in p.states
        )
        if not on_disk and sum(_size(p) for p in parts) <= self.threshold:
            return merge_taking(parts)
        # Too large to merge in memory: the in-memory parts are written as they are and each
        # state's parts kept as runs, merged once when the pass ends (`stored`), so a pair
        # is written and read once, not at every level of the counter.
        _check_parts(parts, "Spiller.merge")
        first = parts[0]
        sizes = (first.n_states, first.n_agents, first.n_actions, first.action_shape)
        runs: list[list[StoredStateObservations]] = [[] for _ in range(sizes[0])]
        while parts:
            part = parts.pop(0)
            directory = self._next()
            for s, st in enumerate(part.states):
                if isinstance(st, _Runs):
                    runs[s] += st.parts
                elif isinstance(st, StoredStateObservations):
                    runs[s].append(st)
                else:
                    runs[s].append(spill_state(st, directory / f"state-{s}", self._owner))
            del part
        return Observations(tuple(_Runs(r) for r in runs), *sizes)

    def stored(self, obs: Observations) -> Observations:
        """``obs`` as a stored grouping (itself if every state is stored already): the runs
        of each state merged (`merge_ranges`, their files removed), the in-memory states
        written."""
        if all(isinstance(st, StoredStateObservations) for st in obs.states):
            return obs
        directory = self._next()
        states = []
        for s, st in enumerate(obs.states):
            if isinstance(st, _Runs):
                states.append(merge_ranges(st.parts, directory / f"state-{s}", self._owner))
                _remove(st.parts, states[-1])
            elif isinstance(st, StoredStateObservations):
                states.append(st)
            else:
                states.append(spill_state(st, directory / f"state-{s}", self._owner))
        return Observations(
            tuple(states), obs.n_states, obs.n_agents, obs.n_actions, obs.action_shape
        )
