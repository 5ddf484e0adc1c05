"""The tabular baseline: empirical means per observed joint action, ignoring tensor structure.

This is what a method that does not use the CP structure can do (DESIGN.md, "Estimators"): it
needs samples at every one of the |U|^n joint actions, which is the O(|U|^n) sample cost that
Theorem 2 improves on. The estimate is kept sparse (a `SparseTensor`
per state) so that it exists and can be compared with the truth at any size; only the
observed joint actions are stored.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import NONE, Instance, Options, Real, validate_params
from ..cp import CPTensor
from ..protocols import by_state, check_batch
from ..sampling import Dataset
from ..sparse import SparseTensor
from .observations import Observations, StateObservations, group_observations

__all__ = ["REWARD_FILLS", "TRANSITION_FILLS", "TabularModel", "fit_tabular"]

REWARD_FILLS: tuple[str, ...] = ("zero", "mean")
TRANSITION_FILLS: tuple[str, ...] = ("uniform", "marginal", "zero")


@dataclass(frozen=True, eq=False)
class TabularModel:
    """Per-state sparse estimates R-hat(s) and P-hat(s) and their sample counts.

    A `tesseract_mb.protocols.Model`: ``rewards`` and ``transitions`` give each table in
    CP form, exactly (`SparseTensor.to_cp`: the fill plus one one-hot component per observed
    joint action, rank 1 + m_s), so a tabular estimate can be planned with like any other.

    Attributes
    ----------
    reward_tables : tuple of SparseTensor (order n), one per state
    transition_tables : tuple of SparseTensor (order n + 1, next state last), one per state
    counts : tuple of int arrays, visits of each stored joint action, one per state
    state_counts : int array (|S|,)
    gamma : float or None
        The discount, if one was given at fit time.
    """

    reward_tables: tuple[SparseTensor, ...]
    transition_tables: tuple[SparseTensor, ...]
    counts: tuple[NDArray[np.int64], ...]
    state_counts: NDArray[np.int64]
    gamma: float | None = None
    method: str = "tabular"

    @property
    def n_observed(self) -> NDArray[np.int64]:
        """Distinct joint actions observed in each state."""
        return np.array([c.shape[0] for c in self.counts], dtype=np.int64)

    @property
    def n_states(self) -> int:
        """|S|."""
        return len(self.reward_tables)

    @property
    def action_shape(self) -> tuple[int, ...]:
        """(|U_1|, ..., |U_n|)."""
        return tuple(self.reward_tables[0].shape)

    @property
    def native_rewards(self) -> tuple[SparseTensor, ...]:
        """The sparse tables themselves (exact distances use them)."""
        return self.reward_tables

    @property
    def native_transitions(self) -> tuple[SparseTensor, ...]:
        """The sparse tables themselves (exact distances use them)."""
        return self.transition_tables

    @cached_property
    def rewards(self) -> tuple[CPTensor, ...]:
        """R-hat(s) in exact CP form (rank 1 + observed joint actions)."""
        return tuple(t.to_cp() for t in self.reward_tables)

    @cached_property
    def transitions(self) -> tuple[CPTensor, ...]:
        """P-hat(s) in exact CP form (rank 1 + observed joint actions)."""
        return tuple(t.to_cp() for t in self.transition_tables)

    def reward_at(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """R-hat(s_j)(u_j) for a batch, looked up in the tables: (N,)."""
        st, ac = check_batch(states, actions, self.n_states, self.action_shape)
        return by_state(st, ac, self.n_states, lambda s, a: self.reward_tables[s].evaluate(a))

    def next_state_probs(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """P-hat(s_j)(u_j, .) for a batch, looked up in the tables: (N, |S|)."""
        st, ac = check_batch(states, actions, self.n_states, self.action_shape)
        tables = self.transition_tables
        return by_state(st, ac, self.n_states, lambda s, a: tables[s].evaluate(a), self.n_states)


@validate_params(
    dataset=Instance((Dataset, Observations), "a Dataset, or its grouping (Observations)"),
    reward_fill=(Options(REWARD_FILLS), Real()),
    transition_fill=Options(TRANSITION_FILLS),
    gamma=(Real(0.0, 1.0, high_open=True), NONE),
)
def fit_tabular(
    dataset: Dataset | Observations,
    *,
    reward_fill: str | float = "zero",
    transition_fill: str = "uniform",
    gamma: float | None = None,
) -> TabularModel:
    """Empirical mean reward and next-state frequencies per observed (s, u).

    Parameters
    ----------
    dataset : Dataset
    reward_fill : {"zero", "mean"} or float, default "zero"
        Value of R-hat(s) at joint actions never observed in s: 0, the mean observed reward
        in s, or a given number.
    transition_fill : {"uniform", "marginal", "zero"}, default "uniform"
        Row P-hat(s)(u, .) at unobserved u: the uniform distribution, the empirical
        next-state distribution of s, or zeros. The first two keep every row a distribution.
    gamma : float in [0, 1), optional
        A discount to store with the model (for planning on it later).

    Returns
    -------
    TabularModel

    Notes
    -----
    One sort of the (s, u) keys groups all samples; sums are ``np.bincount`` scatter-sums,
    so the cost is O(N log N + N n), whatever |U|^n is.
    """
    obs = group_observations(dataset)
    ns = obs.n_states
    state_counts = obs.state_counts
    rewards, transitions, visit_counts = [], [], []
    for s in range(ns):
        o = obs[s]
        r, p = _state_tables(o, int(state_counts[s]), ns, reward_fill, transition_fill)
        rewards.append(r)
        transitions.append(p)
        visit_counts.append(o.counts.astype(np.int64))
    return TabularModel(
        tuple(rewards),
        tuple(transitions),
        tuple(visit_counts),
        state_counts.astype(np.int64),
        gamma=gamma,
    )


def _state_tables(
    o: StateObservations,
    n_s: int,
    ns: int,
    reward_fill: str | float,
    transition_fill: str,
    fills: tuple[float, NDArray[np.float64]] | None = None,
) -> tuple[SparseTensor, SparseTensor]:
    """R-hat(s) and P-hat(s) of `fit_tabular` from state s's grouping alone (``n_s`` its
    samples): the held-out report's baseline fits a grouping a state at a time with it.

    With ``fills`` (`_state_fills` of the whole state), ``o`` may be a range of its rows:
    the tables of those joint actions, to the last bit the whole tables' entries there.
    """
    rf, tf = fills or _state_fills(o, n_s, ns, reward_fill, transition_fill)
    # The coords are distinct by construction (one np.unique), so skip the O(m log m)
    # checks of the validated constructor.
    coords = o.coords
    return (
        SparseTensor._trusted(o.shape, coords, o.reward_mean, np.array([rf]), False),
        SparseTensor._trusted(o.shape, coords, o.next_freq, tf, True),
    )


def _state_fills(
    o: StateObservations, n_s: int, ns: int, reward_fill: str | float, transition_fill: str
) -> tuple[float, NDArray[np.float64]]:
    """The values of `_state_tables` at state s's unobserved joint actions: reward and
    next-state distribution."""
    if isinstance(reward_fill, float):
        rf = reward_fill
    elif reward_fill == "mean" and n_s:
        rf = float(o.total("reward_sum")) / n_s  # a piece at a time if stored
    else:
        rf = 0.0
    if transition_fill == "marginal" and n_s:
        tf = o.total("next_counts") / n_s
    elif transition_fill == "zero":
        tf = np.zeros(ns)
    else:  # "uniform", or "marginal" in a state never visited
        tf = np.full(ns, 1.0 / ns)
    return rf, tf
