"""Groupings kept on disk: each state's per-(s, u) sums in ``.npy`` files, read when used.

The grouping of a large log grows with its distinct (s, u) pairs, 8 (n + 1 + |S|) + 32
bytes each (`tesseract_mb.estimators.observations`), and a fit holds its training and
held-out parts while it fits every state. `spill` writes a grouping's states to a
directory and returns an `Observations` of `StoredStateObservations`: each array is read
from its file whenever an estimator asks for it, and let go when the estimator is done with
it, so a fit holds the arrays of the states it is fitting (as many as its threads) and not
those of every state. `merge_spilled` merges stored groupings a state at a time, writing
each merged state before the next is read.

The files hold plain arrays (``np.save``; read with ``allow_pickle=False``). They are the
caller's to remove: ``fit`` keeps them in a temporary directory removed when it exits.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .observations import (
    Observations,
    StateObservations,
    _check_parts,
    _merge_state,
    _size,
    merge_taking,
)

__all__ = [
    "SPILL_PAIRS",
    "Spiller",
    "StoredStateObservations",
    "merge_spilled",
    "spill",
    "spill_state",
]

#: Merges of a streamed pass with more (s, u) pairs than this go to files (`Spiller`):
#: 2^21 pairs are 256 MiB of grouped sums at n = 6, |S| = 5. Lower costs time: the pass of
#: the 2 x 10^7-row log of benchmarks/bench_fit_scale.py (``fit --method tabular
#: --chunk-rows 200000``) took 53.2 s at 2^20, 45.4 s at 2^21 and 45.3 s in memory.
SPILL_PAIRS = 2**21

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
        ):
            object.__setattr__(self, key, value)  # the parent dataclass is frozen

    def __repr__(self) -> str:
        return (
            f"StoredStateObservations(state={self.state}, shape={self.shape}, "
            f"n_distinct={self._n_distinct}, directory={str(self._dir)!r})"
        )

    def _load(self, name: str) -> NDArray[Any]:
        return np.load(self._dir / f"{name}.npy", allow_pickle=False)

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

    @property
    def n_samples(self) -> int:
        return self._n_samples

    @property
    def n_distinct(self) -> int:
        return self._n_distinct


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
        here = list(per_state[s])
        per_state[s] = []
        loaded = [_read(o) for o in here]
        state = _merge_state(loaded) if len(loaded) > 1 else loaded[0]
        del loaded
        merged.append(spill_state(state, directory / f"state-{s}", owner))
        del state
        if drop:
            _remove([o for o in here if isinstance(o, StoredStateObservations)])
    return Observations(tuple(merged), *sizes)


def _read(obs: StateObservations) -> StateObservations:
    """A stored state read into memory, every array once (an in-memory one: itself)."""
    if not isinstance(obs, StoredStateObservations):
        return obs
    arrays = {name: getattr(obs, name) for name in _ARRAYS}
    return StateObservations(state=obs.state, shape=obs.shape, residuals=obs.residuals, **arrays)


def _remove(stored: list[StoredStateObservations]) -> None:
    """Remove the files of stored states, and their part directories once empty."""
    for st in stored:
        shutil.rmtree(st._dir)
    for parent in {st._dir.parent for st in stored}:
        if parent.exists() and not any(parent.iterdir()):
            parent.rmdir()


class Spiller:
    """Where the merges of a streamed pass go (`tesseract_mb.estimators.streaming.group_split`).

    ``merge`` (`merge_taking`'s signature) merges small in-memory parts in memory, and
    writes a merge of more than ``threshold`` (default `SPILL_PAIRS`) (s, u) pairs, or with
    a stored part, to a new
    directory under ``directory`` (`merge_spilled`), removing the stored parts' files once
    merged: the binary counter of the pass then holds its small parts in memory and one
    state's merge at a time, and the disk its large ones. The merged values are those of
    `merge_taking` (the same merge), so where a part lives never changes a sum.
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
        stored = any(isinstance(st, StoredStateObservations) for p in parts for st in p.states)
        if not stored and sum(_size(p) for p in parts) <= self.threshold:
            return merge_taking(parts)
        # The merger held the only references to the stored parts: their files go.
        return merge_spilled(parts, self._next(), self._owner, drop=True)

    def stored(self, obs: Observations) -> Observations:
        """``obs`` as a stored grouping (itself if every state is stored already)."""
        if all(isinstance(st, StoredStateObservations) for st in obs.states):
            return obs
        return spill(obs, self._next(), self._owner)
