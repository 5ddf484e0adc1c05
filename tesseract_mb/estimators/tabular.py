"""The tabular baseline: empirical means per observed joint action, ignoring tensor structure.

This is what a method that does not use the CP structure can do (DESIGN.md, "Estimators"): it
needs samples at every one of the |U|^n joint actions, which is the O(|U|^n) sample cost that
Theorem 2 improves on. The estimate is kept sparse (a `SparseTensor`
per state) so that it exists and can be compared with the truth at any size; only the
observed joint actions are stored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .._validation import check_choice, check_float
from ..sampling import Dataset
from ..sparse import SparseTensor
from .observations import group_observations

__all__ = ["REWARD_FILLS", "TRANSITION_FILLS", "TabularModel", "fit_tabular"]

REWARD_FILLS: tuple[str, ...] = ("zero", "mean")
TRANSITION_FILLS: tuple[str, ...] = ("uniform", "marginal", "zero")


@dataclass(frozen=True, eq=False)
class TabularModel:
    """Per-state sparse estimates R-hat(s) and P-hat(s) and their sample counts.

    Attributes
    ----------
    rewards : tuple of SparseTensor (order n), one per state
    transitions : tuple of SparseTensor (order n + 1, next state last), one per state
    counts : tuple of int arrays, visits of each stored joint action, one per state
    state_counts : int array (|S|,)
    """

    rewards: tuple[SparseTensor, ...]
    transitions: tuple[SparseTensor, ...]
    counts: tuple[NDArray[np.int64], ...]
    state_counts: NDArray[np.int64]

    @property
    def n_observed(self) -> NDArray[np.int64]:
        """Distinct joint actions observed in each state."""
        return np.array([c.shape[0] for c in self.counts], dtype=np.int64)


def fit_tabular(
    dataset: Dataset,
    *,
    reward_fill: str | float = "zero",
    transition_fill: str = "uniform",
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

    Returns
    -------
    TabularModel

    Notes
    -----
    One sort of the (s, u) keys groups all samples; sums are ``np.bincount`` scatter-sums,
    so the cost is O(N log N + N n), whatever |U|^n is.
    """
    f = "fit_tabular"
    if not isinstance(dataset, Dataset):
        raise TypeError(
            f"The 'dataset' parameter of {f} must be a Dataset. Got {type(dataset).__name__}."
        )
    if isinstance(reward_fill, str):
        check_choice(reward_fill, "reward_fill", REWARD_FILLS, func=f)
    else:
        reward_fill = check_float(reward_fill, "reward_fill", func=f)
    check_choice(transition_fill, "transition_fill", TRANSITION_FILLS, func=f)
    obs = group_observations(dataset)
    ns, shape = obs.n_states, obs.shape
    state_counts = obs.state_counts
    rewards, transitions, visit_counts = [], [], []
    for s in range(ns):
        o = obs[s]
        if isinstance(reward_fill, float):
            rf = reward_fill
        elif reward_fill == "mean" and state_counts[s]:
            rf = float(o.reward_sum.sum()) / state_counts[s]
        else:
            rf = 0.0
        if transition_fill == "marginal" and state_counts[s]:
            tf = o.next_counts.sum(axis=0) / state_counts[s]
        elif transition_fill == "zero":
            tf = np.zeros(ns)
        else:  # "uniform", or "marginal" in a state never visited
            tf = np.full(ns, 1.0 / ns)
        # The coords are distinct by construction (one np.unique), so skip the O(m log m)
        # checks of the validated constructor.
        rewards.append(SparseTensor._trusted(shape, o.coords, o.reward_mean, np.array([rf]), False))
        transitions.append(SparseTensor._trusted(shape, o.coords, o.next_freq, tf, True))
        visit_counts.append(o.counts.astype(np.int64))
    return TabularModel(
        tuple(rewards), tuple(transitions), tuple(visit_counts), state_counts.astype(np.int64)
    )
