"""Observations per state: the distinct joint actions seen, with sums over their samples.

Every estimator starts here. One sort of the (s, u) keys of a `Dataset`
groups its N samples into, for each state s, the m_s distinct joint actions that were observed
together with their visit counts, reward sums, next-state counts and the importance-weighted
sums that the moment tensors need. Everything is a scatter-sum (``np.bincount``) over the
samples: O(N log N + N n) time, O(m n + m |S|) memory, never a |U|^n array.

The grouped sums are sufficient statistics that add up: `merge_observations` combines the
groupings of any partition of the samples into the grouping of all of them (counts and
float sums alike: the float sums are exact sums rounded once, `_exact_sums`), so
`group_observations_chunked` groups a dataset given as chunks (a log read a piece at a
time) holding one chunk and the distinct (s, u) seen so far, never all the rows.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..cp import check_dense_size
from ..sampling import Dataset
from ..sparse import row_keys
from ._exact_sums import Bins, add_double_doubles, exact_bincount

__all__ = [
    "Observations",
    "StateObservations",
    "group_observations",
    "group_observations_chunked",
    "merge_observations",
]


#: Rows a `StateObservations.total` sums at a time.
TOTAL_ROWS = 2**17


def _total(read: Callable[[str, int, int], NDArray[Any]], name: str, m: int) -> NDArray[Any]:
    total: Any = None
    for lo in range(0, max(m, 1), TOTAL_ROWS):
        part = read(name, lo, min(lo + TOTAL_ROWS, m)).sum(axis=0)
        total = part if total is None else total + part
    return np.asarray(total)


@dataclass(frozen=True, eq=False)
class StateObservations:
    """What was observed in one state s, per distinct joint action.

    Attributes
    ----------
    state : int
    shape : tuple of int
        (|U_1|, ..., |U_n|).
    coords : int array (m, n)
        Distinct joint actions observed in s, sorted lexicographically.
    counts : int array (m,)
        Visits of each.
    reward_sum, reward_sq_sum : float arrays (m,)
        Sums of the observed rewards and of their squares.
    next_counts : int array (m, |S|)
        How often each next state followed.
    inv_prob_sum : float array (m,), or None
        sum_t 1 / pi(u_t | s) over the samples of each joint action (NaN where a sample's
        behaviour probability is not known, as in logged data without it; so are the other
        importance-weighted sums). None, as the other two, in a grouping made without
        them (``group_observations(..., ipw=False)``: for the methods that do not use them).
    reward_ipw_sum : float array (m,), or None
        sum_t r_t / pi(u_t | s).
    next_ipw_sum : float array (m, |S|), or None
        sum_t 1[s_{t+1} = s'] / pi(u_t | s).
    residuals : dict of str to float array, optional
        For each float sum above, what rounding it once left (exact sum = value +
        residual): the float sums are exact sums rounded once, so that a grouping merged
        from chunks (`merge_observations`) has the same values whatever the chunks
        (`tesseract_mb.estimators._exact_sums`). None: all zero.
    """

    state: int
    shape: tuple[int, ...]
    coords: NDArray[np.int64]
    counts: NDArray[np.int64]
    reward_sum: NDArray[np.float64]
    reward_sq_sum: NDArray[np.float64]
    next_counts: NDArray[np.int64]
    inv_prob_sum: NDArray[np.float64] | None = None
    reward_ipw_sum: NDArray[np.float64] | None = None
    next_ipw_sum: NDArray[np.float64] | None = None
    residuals: dict[str, NDArray[np.float64]] | None = field(default=None, repr=False)

    def residual(self, name: str) -> NDArray[np.float64]:
        """The residual of the float sum ``name`` (zeros if none was kept)."""
        value = getattr(self, name)
        if value is None:
            self.require_ipw(f"residual({name!r})")
        if self.residuals is None or name not in self.residuals:
            return np.zeros_like(value)
        return self.residuals[name]

    @property
    def has_ipw(self) -> bool:
        """Whether the importance-weighted sums were kept (see ``inv_prob_sum``)."""
        return self.inv_prob_sum is not None

    def require_ipw(self, what: str) -> None:
        """Raise a clear error if the importance-weighted sums that ``what`` needs were not
        kept (the one check behind every consumer of them)."""
        if not self.has_ipw:
            raise ValueError(
                f"{what} needs the importance-weighted sums of the samples, and this grouping "
                "was made without them (group_observations(..., ipw=False)); group the "
                "samples with ipw=True."
            )

    @property
    def n_samples(self) -> int:
        """N_s, the number of samples recorded in this state."""
        return int(self.counts.sum())

    @property
    def n_distinct(self) -> int:
        """m_s, the number of distinct joint actions observed."""
        return int(self.coords.shape[0])

    def total(self, name: str) -> NDArray[Any]:
        """The sum over the joint actions of one array (e.g. "reward_sum", "next_counts"),
        `TOTAL_ROWS` rows at a time and the parts added in order: the same bits whether
        the grouping is in memory or stored (whose override reads a part at a time)."""
        return _total(self.rows_of, name, self.n_distinct)

    def rows_of(self, name: str, lo: int, hi: int) -> NDArray[Any]:
        """Rows [lo, hi) of one array (a stored state reads them from its file)."""
        return getattr(self, name)[lo:hi]  # type: ignore[no-any-return]

    @property
    def reward_mean(self) -> NDArray[np.float64]:
        """Empirical mean reward of each observed joint action."""
        return self.reward_sum / np.maximum(self.counts, 1)

    @property
    def next_freq(self) -> NDArray[np.float64]:
        """Empirical next-state distribution of each observed joint action: (m, |S|)."""
        return self.next_counts / np.maximum(self.counts, 1)[:, None]

    @property
    def smoothed_next(self) -> NDArray[np.float64]:
        """The state's next-state frequencies over all its samples, with one pseudo-count
        spread evenly over the next states (1/|S| each): every entry positive, uniform for
        an unvisited state. The default q_0 that completed estimates shrink toward."""
        counts = self.next_counts.sum(axis=0) + 1.0 / self.next_counts.shape[1]
        return counts / counts.sum()


@dataclass(frozen=True, eq=False)
class Observations:
    """`StateObservations` for every state of a dataset."""

    states: tuple[StateObservations, ...]
    n_states: int
    n_agents: int
    n_actions: int
    action_shape: tuple[int, ...] | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        """(|U_1|, ..., |U_n|) ((|U|,) * n unless the agents' action counts differ)."""
        return self.action_shape or (self.n_actions,) * self.n_agents

    @property
    def state_counts(self) -> NDArray[np.int64]:
        """N_s for every state."""
        return np.array([o.n_samples for o in self.states], dtype=np.int64)

    @property
    def n_samples(self) -> int:
        """N, the samples grouped."""
        return int(sum(o.n_samples for o in self.states))

    @property
    def has_ipw(self) -> bool:
        """Whether the importance-weighted sums were kept (``group_observations(ipw=True)``)."""
        return all(o.has_ipw for o in self.states)

    @property
    def has_behaviour_prob(self) -> bool:
        """Whether every sample's behaviour probability was known (a NaN one makes its
        joint action's importance-weighted sums NaN) and the sums were kept."""
        return self.has_ipw and all(bool(np.all(np.isfinite(o.inv_prob_sum))) for o in self.states)

    def require_behaviour_prob(self, what: str) -> None:
        """Raise a clear error if ``what`` (a method needing pi(u_t | s_t)) cannot run."""
        for o in self.states:
            o.require_ipw(what)
        if not self.has_behaviour_prob:
            raise ValueError(
                f"{what} needs the behaviour probabilities pi(u_t | s_t) of the samples "
                "(importance weights); some of the grouped samples have none. Log them (a "
                "'behaviour_prob' column) or use a method that does not need them (als, "
                "tabular)."
            )

    def reward_total(self) -> float:
        """The sum of every sample's reward."""
        return float(sum(float(o.total("reward_sum")) for o in self.states))

    def next_state_counts(self) -> NDArray[np.int64]:
        """How often each next state followed, over all samples: (|S|,)."""
        out = np.zeros(self.n_states, dtype=np.int64)
        for o in self.states:
            out += o.total("next_counts")
        return out

    def __getitem__(self, s: int) -> StateObservations:
        return self.states[s]

    def __len__(self) -> int:
        return len(self.states)


def group_observations(dataset: Dataset | Observations, *, ipw: bool = True) -> Observations:
    """Group a dataset's samples by state and joint action (one sort, then scatter-sums).

    A grouping (`Observations`, e.g. of a log streamed in chunks) is returned as it is,
    with or without the importance-weighted sums, whatever ``ipw``. ``ipw=False`` leaves
    out the importance-weighted sums (``inv_prob_sum``, ``reward_ipw_sum``,
    ``next_ipw_sum``: None), which only the moment methods (rtpm) use: 2 + |S| of the
    4 + |S| float sums per (s, u) pair, their memory and their merges.
    """
    if isinstance(dataset, Observations):
        return dataset
    if not isinstance(dataset, Dataset):
        raise TypeError(
            f"The 'dataset' parameter must be a Dataset. Got {type(dataset).__name__} instead."
        )
    ns, n, nu = dataset.n_states, dataset.n_agents, dataset.n_actions
    shape = dataset.action_shape
    rows = np.concatenate([dataset.states[:, None], dataset.actions], axis=1)
    keys = row_keys(rows, (ns, *shape))
    _, first, inverse, counts = np.unique(
        keys, return_index=True, return_inverse=True, return_counts=True
    )
    m = counts.shape[0]
    # The next-state counts are dense over |S|: m x |S| entries, guarded like any dense array.
    check_dense_size((m, ns), 10**8, what="next-state count table (distinct (s, u) x |S|)")
    inverse = inverse.ravel()
    r = dataset.rewards
    # Exact sums rounded once (value, residual): the same values however the samples are
    # chunked and merged (see _exact_sums).
    b = Bins(inverse, m)
    pairs = {
        "reward_sum": exact_bincount(inverse, r, m, bins=b),
        "reward_sq_sum": exact_bincount(inverse, r * r, m, bins=b),
    }
    flat = inverse * ns + dataset.next_states
    next_counts = np.bincount(flat, minlength=m * ns).reshape(m, ns)
    if ipw:
        inv_p = 1.0 / dataset.behaviour_prob
        pairs["inv_prob_sum"] = exact_bincount(inverse, inv_p, m, bins=b)
        pairs["reward_ipw_sum"] = exact_bincount(inverse, r * inv_p, m, bins=b)
        nv, nr = exact_bincount(flat, inv_p, m * ns)
        pairs["next_ipw_sum"] = (nv.reshape(m, ns), nr.reshape(m, ns))
    key_state = dataset.states[first]  # unique keys are sorted by state first
    bounds = np.searchsorted(key_state, np.arange(ns + 1))
    per_state = []
    for s in range(ns):
        sl = slice(int(bounds[s]), int(bounds[s + 1]))
        per_state.append(
            StateObservations(
                state=s,
                shape=shape,
                coords=dataset.actions[first[sl]],
                counts=counts[sl].astype(np.int64),
                next_counts=next_counts[sl].astype(np.int64),
                # copies, not views of the whole chunk's arrays: a merge can then let
                # each state's parts go on its own (merge_taking)
                **{k: v[sl].copy() for k, (v, _) in pairs.items()},
                residuals={k: res[sl].copy() for k, (_, res) in pairs.items()},
            )
        )
    return Observations(tuple(per_state), ns, n, nu, shape)


#: The float sums of `StateObservations`, merged by adding: always, and the importance-
#: weighted ones (kept with ``ipw=True``).
_SUMS = ("reward_sum", "reward_sq_sum")
_IPW_SUMS = ("inv_prob_sum", "reward_ipw_sum", "next_ipw_sum")


def merge_observations(parts: Sequence[Observations]) -> Observations:
    """The grouping of the union of the samples behind ``parts`` (groupings of disjoint
    pieces of one dataset, `group_observations`).

    Per state, the joint actions of all parts are merged (sorted as `group_observations`
    sorts them) and their counts and sums added: counts exactly, and float sums as the
    double-doubles `group_observations` keeps (value + residual), so the merged values are
    the exact sums rounded once, as grouping all the samples at once gives them, whatever
    the parts and their order (tests/test_observations.py asserts equality), barring a bin
    whose parts' sums cancel to far below their size (`_exact_sums.add_double_doubles`).
    One part is returned as it is; `merge_taking` is the same merge, letting the parts go.
    The importance-weighted sums are merged if every part kept them (``ipw=True``), else
    left out.

    Raises
    ------
    ValueError
        If ``parts`` is empty or the parts disagree on the number of states or the agents'
        action counts.
    """
    return merge_taking(list(parts))


def _check_parts(parts: list[Observations], func: str = "merge_observations") -> None:
    """merge_observations' checks of its parts (errors name ``func``)."""
    if not all(isinstance(p, Observations) for p in parts):
        raise TypeError(
            f"The 'parts' parameter of {func} must hold Observations (group_observations results)."
        )
    if not parts:
        raise ValueError(f"The 'parts' parameter of {func} must not be empty.")
    first = parts[0]
    for p in parts[1:]:
        if (p.n_states, p.shape) != (first.n_states, first.shape):
            raise ValueError(
                f"The 'parts' parameter of {func} must hold groupings of one "
                f"state and action space: got {first.n_states} states x {first.shape} and "
                f"{p.n_states} states x {p.shape}."
            )


#: Entries of a merged next-state table above which it is summed a column at a time.
_COLUMN_WISE = 2**22
#: Next-state tables of at most this many columns (|S|) are always summed column-wise.
_FEW_COLUMNS = 16


def _flat(inverse: NDArray[np.int64], ns: int) -> NDArray[np.int64]:
    """The flat index into an (m, ns) table of each row's ns entries."""
    return (inverse[:, None] * ns + np.arange(ns)[None, :]).ravel()


def _merge_state(parts: list[StateObservations]) -> StateObservations:
    """One state's groupings merged: np.unique over the joint-action keys, bincount sums."""
    shape = parts[0].shape
    coords = np.concatenate([p.coords for p in parts])
    _, first, inverse = np.unique(row_keys(coords, shape), return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    m = first.shape[0]
    # As in group_observations: the next-state counts are dense over |S|, guarded.
    ns = parts[0].next_counts.shape[1]
    check_dense_size((m, ns), 10**8, what="next-state count table (distinct (s, u) x |S|)")
    # A next-state table (m x |S|) is summed a column at a time, sharing the rows' Bins
    # (the scatter buffers, a merge's peak memory, the size of one column), unless |S| is
    # large and the table small: then in one call over its flat index, so that the |S|
    # states do not make |S|^2 calls.
    rows = (inverse, Bins(inverse, m))
    by_column = ns <= _FEW_COLUMNS or m * ns > _COLUMN_WISE
    if not by_column:
        flat_index = _flat(inverse, ns)
        flat = (flat_index, Bins(flat_index, m * ns))

    def blocks(name: str) -> Iterator[tuple[Any, NDArray[Any], NDArray[Any], Bins]]:
        """(where in the output, the parts' values there, the index, its Bins)."""
        if getattr(parts[0], name).ndim == 1:
            yield slice(None), *_gather(parts, name, slice(None)), *rows
        elif not by_column:
            yield slice(None), *_gather(parts, name, slice(None)), *flat
        else:
            for j in range(ns):
                yield (slice(None), j), *_gather(parts, name, (slice(None), j)), *rows

    def count(name: str) -> NDArray[np.int64]:
        out = np.zeros((m, *getattr(parts[0], name).shape[1:]), dtype=np.int64)
        for at, x, _, index, b in blocks(name):
            # Counts are integers below 2^53: their float sums are exact.
            total = np.bincount(index, weights=x.ravel().astype(float), minlength=b.size)
            out[at] = total.reshape(out[at].shape)
        return out

    def add(name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        value = np.zeros((m, *getattr(parts[0], name).shape[1:]))
        residual = np.zeros_like(value)
        for at, x, res, index, b in blocks(name):
            v, r = add_double_doubles(index, x.ravel(), res.ravel(), b.size, bins=b)
            value[at], residual[at] = v.reshape(value[at].shape), r.reshape(value[at].shape)
        return value, residual

    # The importance-weighted sums are merged when every part kept them.
    ipw = all(p.has_ipw for p in parts)
    pairs = {k: add(k) for k in (*_SUMS, *(_IPW_SUMS if ipw else ()))}
    return StateObservations(
        state=parts[0].state,
        shape=shape,
        coords=coords[first],
        counts=count("counts"),
        next_counts=count("next_counts"),
        **{k: v for k, (v, _) in pairs.items()},
        residuals={k: res for k, (_, res) in pairs.items()},
    )


def _gather(
    parts: list[StateObservations], name: str, at: Any
) -> tuple[NDArray[Any], NDArray[np.float64]]:
    """The parts' ``name`` at ``at``, concatenated, and their residuals (zeros for counts)."""
    x = np.concatenate([getattr(p, name)[at] for p in parts])
    if name in ("counts", "next_counts"):
        return x, np.zeros(0)
    return x, np.concatenate([p.residual(name)[at] for p in parts])


def group_observations_chunked(chunks: Iterable[Dataset], *, ipw: bool = True) -> Observations:
    """`group_observations` of the concatenation of ``chunks`` (datasets over one state and
    action space), holding one chunk and the running grouping at a time.

    Each chunk is grouped and merged (`merge_observations`) as a binary counter does: a
    part is merged into the one below it on the stack while that one is at most twice its
    size (distinct (s, u) pairs), so every pair takes part in O(log chunks) merges and the
    stack holds a few times the distinct pairs seen, never the rows. (Merging every chunk
    into one running total re-sorts it each time: its cost grows with the square of the
    number of chunks.) One chunk gives `group_observations` of it exactly; ``ipw`` is
    `group_observations`'.

    Raises
    ------
    ValueError
        If ``chunks`` is empty, or the chunks disagree on the state or action space.
    """
    merger = _Merger()
    for chunk in chunks:
        merger.add(group_observations(chunk, ipw=ipw))
    if merger.empty:
        raise ValueError(
            "The 'chunks' parameter of group_observations_chunked must hold at least one Dataset."
        )
    return merger.result()


class _Merger:
    """Groupings added one at a time and merged as a binary counter (see
    `group_observations_chunked`); ``merge`` is `merge_taking` or one with its signature
    (`tesseract_mb.estimators.stored.Spiller.merge`, writing large merges to files)."""

    def __init__(self, merge: Callable[[list[Observations]], Observations] | None = None) -> None:
        self._stack: list[Observations] = []
        self._merge = merge_taking if merge is None else merge

    @property
    def empty(self) -> bool:
        return not self._stack

    def add(self, obs: Observations) -> None:
        stack = self._stack
        stack.append(obs)
        del obs  # the stack holds the only reference the merges below may let go
        while len(stack) > 1 and _size(stack[-2]) <= 2 * _size(stack[-1]):
            pair = [stack.pop(), stack.pop()]  # top, below: no other reference kept
            pair.reverse()
            stack.append(self._merge(pair))

    def result(self) -> Observations:
        """The merge of everything added (one grouping: itself); the parts are let go."""
        stack, self._stack = self._stack, []
        return self._merge(stack)


def merge_taking(parts: list[Observations]) -> Observations:
    """`merge_observations` of ``parts``, which it empties: each state's parts are let go
    once that state is merged, so the parts and the merge are held at once for one state
    only (the caller must hold no other reference to them)."""
    _check_parts(parts)
    if len(parts) == 1:
        return parts.pop()
    sizes = (parts[0].n_states, parts[0].n_agents, parts[0].n_actions, parts[0].shape)
    per_state = [[p.states[s] for p in parts] for s in range(sizes[0])]
    parts.clear()
    merged = []
    for s in range(sizes[0]):
        merged.append(_merge_state(per_state[s]))
        per_state[s] = []
    return Observations(tuple(merged), *sizes)


def _size(obs: Observations) -> int:
    """Distinct (s, u) pairs of a grouping: what its memory grows with."""
    return sum(s.n_distinct for s in obs.states)
