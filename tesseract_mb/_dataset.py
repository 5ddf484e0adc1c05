"""The `Dataset` of transitions: its columns, invariants and views, and `from_arrays`.

Columnar transitions with their behaviour policies when known, from the sampler
(`tesseract_mb.sampling`) or logged data (`Dataset.from_arrays`, `tesseract_mb.logs`); the
estimators and Algorithm 1 read it. Users import it from `tesseract_mb.sampling` (re-exported).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._dataset_columns import (
    MAX_ACTIONS,
    MAX_STATES,
    _action_counts,
    _behaviour_column,
    _float_column,
    _int_column,
    _state_count,
)
from ._validation import as_array, check_choice, check_int
from .policies import check_policy

REWARD_NOISES: tuple[str, ...] = ("bernoulli", "gaussian", "none")
#: How a dataset's rewards were observed: a sampler noise, or "unknown" for logged data.
DATASET_NOISES: tuple[str, ...] = (*REWARD_NOISES, "unknown")


def _ro(a: ArrayLike, dtype: Any) -> NDArray[Any]:
    src = np.asarray(a)
    if np.dtype(dtype).kind == "i" and src.size and src.dtype.kind not in "iu":
        raise TypeError(f"expected integers, got dtype {src.dtype}")
    out = np.array(src, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Dataset:
    """Columnar transitions ``(s_t, u_t, r_t, s_{t+1})``, with their behaviour policies if known.

    A dataset comes from the sampler (`sample_transitions`, every field known) or from
    logged data (`Dataset.from_arrays` and the readers of `tesseract_mb.logs`), where the
    behaviour policy is usually unknown: ``policy_index`` is then -1 and ``behaviour_prob``
    NaN (or the logged per-sample probabilities). Only the importance-weighted moment
    estimators need behaviour probabilities; `require_behaviour_prob` is their check.

    Attributes
    ----------
    states, next_states : int arrays (N,)
    actions : int array (N, n)
    rewards : float array (N,)
        Observed (noisy) rewards.
    behaviour_prob : float array (N,)
        pi(u_t | s_t) = prod_i pi_i(u_{t,i} | s_t) under the policy that drew the sample, in
        (0, 1]; NaN where it is not known.
    policies : float array (m, |S|, n, |U|)
        The behaviour policies used (m >= 0); ``policy_index[t]`` says which one drew sample t
        (Algorithm 1 changes its behaviour policy between episodes), -1 if none is known.
        Agents with fewer than |U| actions have zero probability on the padding.
    policy_index, chain : int arrays (N,)
        ``chain`` numbers the trajectory (sampler chain, logged episode) of every sample.
    n_states : int
    n_actions : int
        |U|, the largest per-agent action count.
    reward_noise : str
        How the rewards were observed: "bernoulli", "gaussian", "none" or "unknown".
    action_counts : tuple of int, optional
        |U_i| of every agent (default: ``n_actions`` for all).
    terminal : bool array (N,), optional
        Whether the environment ended the episode with this transition (its next state is
        terminal: nothing follows it; default all False). Time limits are not terminal.
    """

    states: NDArray[np.int64]
    actions: NDArray[np.int64]
    rewards: NDArray[np.float64]
    next_states: NDArray[np.int64]
    behaviour_prob: NDArray[np.float64]
    policies: NDArray[np.float64]
    policy_index: NDArray[np.int64]
    chain: NDArray[np.int64]
    n_states: int
    n_actions: int
    reward_noise: str = "bernoulli"
    action_counts: tuple[int, ...] | None = None
    terminal: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name, dt in (
            ("states", np.int64),
            ("actions", np.int64),
            ("next_states", np.int64),
            ("policy_index", np.int64),
            ("chain", np.int64),
            ("rewards", float),
            ("behaviour_prob", float),
            ("policies", float),
        ):
            try:
                set_(self, name, _ro(getattr(self, name), dt))
            except (TypeError, ValueError) as exc:
                raise TypeError(f"The {name!r} field of Dataset must be an array of {dt}.") from exc
        set_(
            self,
            "n_states",
            check_int(self.n_states, "n_states", low=1, high=MAX_STATES, func="Dataset"),
        )
        set_(
            self,
            "n_actions",
            check_int(self.n_actions, "n_actions", low=1, high=MAX_ACTIONS, func="Dataset"),
        )
        check_choice(self.reward_noise, "reward_noise", DATASET_NOISES, func="Dataset")
        n_agents = self.actions.shape[1] if self.actions.ndim == 2 else 0
        if self.action_counts is None:
            counts: tuple[int, ...] = (self.n_actions,) * n_agents
        else:
            if isinstance(self.action_counts, str | bytes) or not hasattr(
                self.action_counts, "__len__"
            ):
                raise TypeError("The 'action_counts' field of Dataset must be a tuple of ints.")
            counts = tuple(
                check_int(c, "action_counts", low=1, func="Dataset") for c in self.action_counts
            )
            if len(counts) != n_agents or max(counts, default=self.n_actions) != self.n_actions:
                raise ValueError(
                    f"The 'action_counts' field of Dataset must hold one count per agent "
                    f"({n_agents}) with maximum n_actions={self.n_actions}. Got {counts}."
                )
        set_(self, "action_counts", counts)
        term = (
            np.zeros(self.states.shape[0], dtype=bool) if self.terminal is None else self.terminal
        )
        term_arr = np.asarray(term)
        if term_arr.dtype != bool or term_arr.shape != self.states.shape[:1]:
            raise TypeError(
                f"The 'terminal' field of Dataset must be a bool array of shape "
                f"({self.states.shape[0]},). Got {term_arr.dtype} of shape {term_arr.shape}."
            )
        set_(self, "terminal", _ro(term_arr, bool))
        self._validate()

    def _validate(self) -> None:
        n_samples = self.states.shape[0]
        if self.states.ndim != 1:
            raise ValueError(f"Dataset 'states' must be 1-d. Got shape {self.states.shape}.")
        if (
            self.actions.ndim != 2
            or self.actions.shape[0] != n_samples
            or self.actions.shape[1] < 1
        ):
            raise ValueError(
                f"Dataset 'actions' must have shape ({n_samples}, n). Got {self.actions.shape}."
            )
        for name in ("rewards", "next_states", "behaviour_prob", "policy_index", "chain"):
            arr = getattr(self, name)
            if arr.shape != (n_samples,):
                raise ValueError(
                    f"Dataset {name!r} must have shape ({n_samples},). Got {arr.shape}."
                )
        if not np.all(np.isfinite(self.rewards)):
            raise ValueError("Dataset 'rewards' contains NaN or infinity.")
        for name, arr, hi in (
            ("states", self.states, self.n_states),
            ("next_states", self.next_states, self.n_states),
        ):
            if arr.size and (arr.min() < 0 or arr.max() >= hi):
                raise ValueError(f"Dataset {name!r} must hold integers in [0, {hi - 1}].")
        if n_samples:
            top = np.asarray(self.action_counts)
            bad = (self.actions < 0) | (self.actions >= top)
            if bad.any():
                row, agent = np.argwhere(bad)[0]
                raise ValueError(
                    f"Dataset 'actions' of agent {agent} must hold integers in "
                    f"[0, {top[agent] - 1}]. Got {self.actions[row, agent]} at index {row}."
                )
        if n_samples and self.chain.min() < 0:
            raise ValueError("Dataset 'chain' must hold non-negative integers.")
        prob = self.behaviour_prob
        known_p = np.isfinite(prob)
        if np.any(np.isinf(prob)) or np.any((prob[known_p] <= 0) | (prob[known_p] > 1 + 1e-12)):
            raise ValueError(
                "Dataset 'behaviour_prob' must hold probabilities in (0, 1], or NaN where the "
                "behaviour probability is not known."
            )
        self._validate_policies()

    def _validate_policies(self) -> None:
        pols = self.policies
        if pols.ndim != 4 or pols.shape[1:] != (self.n_states, self.n_agents, self.n_actions):
            raise ValueError(
                "Dataset 'policies' must have shape (m, |S|, n, |U|) = "
                f"(m, {self.n_states}, {self.n_agents}, {self.n_actions}). Got {pols.shape}."
            )
        if pols.shape[0]:
            # all policies in one check (a dataset grown episode by episode holds thousands);
            # only a failure is located policy by policy, for the message
            try:
                check_policy(
                    pols.reshape(-1, *pols.shape[2:]),
                    action_counts=self.action_counts,
                    name="policies",
                )
            except ValueError:
                for j in range(pols.shape[0]):
                    check_policy(pols[j], action_counts=self.action_counts, name=f"policies[{j}]")
                raise
        if self.n_samples and (
            self.policy_index.min() < -1 or self.policy_index.max() >= pols.shape[0]
        ):
            raise ValueError(
                f"Dataset 'policy_index' must hold integers in [-1, {pols.shape[0] - 1}] "
                "(-1: the behaviour policy is not known)."
            )
        known = self.policy_index >= 0
        if known.any():
            expect = self.per_agent_probs()[known].prod(axis=1)
            if not np.allclose(expect, self.behaviour_prob[known], rtol=1e-9, atol=0.0):
                raise ValueError(
                    "Dataset 'behaviour_prob' disagrees with its policies: it must equal "
                    "prod_i pi_i(u_i | s) under policies[policy_index]."
                )

    @classmethod
    def from_arrays(
        cls,
        states: ArrayLike,
        actions: ArrayLike,
        rewards: ArrayLike,
        next_states: ArrayLike,
        *,
        n_states: int | None = None,
        n_actions: int | Sequence[int] | None = None,
        episode: ArrayLike | None = None,
        behaviour_prob: ArrayLike | None = None,
        reward_noise: str = "unknown",
    ) -> Dataset:
        """A dataset from logged transitions: the door for a researcher's own data.

        Parameters
        ----------
        states, next_states : int arrays (N,), N >= 1
            States numbered 0..|S|-1.
        actions : int array (N, n), or (N,) for one agent
            Every agent's action, numbered 0..|U_i|-1.
        rewards : float array (N,)
            Finite observed rewards.
        n_states : int, optional
            |S| (default: the largest state seen, plus one).
        n_actions : int or sequence of n ints, optional
            |U| of every agent, or each agent's own |U_i| (default: per agent, the largest
            action seen plus one). Agents may have different action counts.
        episode : int array (N,), optional
            Trajectory (episode) of every transition; stored as ``chain``, renumbered
            0..E-1 in increasing order of the given ids (default: one trajectory).
        behaviour_prob : float array (N,), optional
            pi(u_t | s_t) of the logging policy, in (0, 1]; only the importance-weighted
            moment estimators (``rtpm``) need it, and they say so when it is missing.
        reward_noise : {"unknown", "bernoulli", "gaussian", "none"}, default "unknown"

        Returns
        -------
        Dataset
            With ``policy_index`` -1 (no behaviour policy is known) and an empty
            ``policies`` array.

        Raises
        ------
        TypeError, ValueError
            Naming the parameter, the first offending row and what is allowed.

        Examples
        --------
        >>> d = Dataset.from_arrays([0, 1, 1], [[0, 2], [1, 0], [1, 1]], [0.5, 1.0, 0.0],
        ...                         [1, 1, 0])
        >>> d.n_samples, d.n_states, d.action_counts, d.has_behaviour_prob
        (3, 2, (2, 3), False)
        """
        f = "Dataset.from_arrays"
        st = _int_column(states, "states", f)
        n_rows = st.shape[0]
        if n_rows == 0:
            raise ValueError(f"The 'states' parameter of {f} holds no transitions; need N >= 1.")
        ac_raw = as_array(actions, "actions", f)
        if ac_raw.ndim == 1:
            ac_raw = ac_raw[:, None]
        ac = _int_column(ac_raw, "actions", f, ndim=2, rows=n_rows)
        if ac.shape[1] < 1:
            raise ValueError(f"The 'actions' parameter of {f} needs at least one agent (column).")
        nx = _int_column(next_states, "next_states", f, rows=n_rows)
        rw = _float_column(rewards, "rewards", f, rows=n_rows)
        n_agents = ac.shape[1]
        ns = _state_count(st, nx, n_states, f)
        counts = _action_counts(ac, n_actions, f)
        if episode is None:
            chain = np.zeros(n_rows, dtype=np.int64)
        else:
            ep = _int_column(episode, "episode", f, rows=n_rows)
            chain = np.unique(ep, return_inverse=True)[1].ravel().astype(np.int64)
        prob = _behaviour_column(behaviour_prob, n_rows, f)
        check_choice(reward_noise, "reward_noise", DATASET_NOISES, func=f)
        u_max = max(counts)
        return cls(
            states=st,
            actions=ac,
            rewards=rw,
            next_states=nx,
            behaviour_prob=prob,
            policies=np.zeros((0, ns, n_agents, u_max)),
            policy_index=np.full(n_rows, -1, dtype=np.int64),
            chain=chain,
            n_states=ns,
            n_actions=u_max,
            reward_noise=reward_noise,
            action_counts=counts,
        )

    @property
    def n_samples(self) -> int:
        """N."""
        return int(self.states.shape[0])

    @property
    def n_agents(self) -> int:
        """n."""
        return int(self.actions.shape[1])

    @property
    def action_shape(self) -> tuple[int, ...]:
        """(|U_1|, ..., |U_n|), the shape of the joint action space."""
        assert self.action_counts is not None  # set by __post_init__
        return tuple(self.action_counts)

    @property
    def has_behaviour_prob(self) -> bool:
        """Whether every sample's behaviour probability is known."""
        return bool(np.all(np.isfinite(self.behaviour_prob)))

    def require_behaviour_prob(self, what: str) -> None:
        """Raise a clear error if ``what`` (a method needing pi(u_t | s_t)) cannot run."""
        if not self.has_behaviour_prob:
            missing = int(np.count_nonzero(~np.isfinite(self.behaviour_prob)))
            raise ValueError(
                f"{what} needs the behaviour probabilities pi(u_t | s_t) of the samples "
                f"(importance weights); {missing} of {self.n_samples} samples have none. Log "
                "them (a 'behaviour_prob' column) or use a method that does not need them "
                "(als, als-mom, tabular)."
            )

    def per_agent_probs(self) -> NDArray[np.float64]:
        """pi_i(u_{t,i} | s_t) for every sample and agent: shape (N, n), NaN if unknown."""
        n = self.n_agents
        out = np.full((self.n_samples, n), np.nan)
        known = self.policy_index >= 0
        if known.any():
            out[known] = self.policies[
                self.policy_index[known, None],
                self.states[known, None],
                np.arange(n)[None, :],
                self.actions[known],
            ]
        return out

    def state_counts(self) -> NDArray[np.int64]:
        """Number of samples recorded in each state: shape (|S|,)."""
        return np.bincount(self.states, minlength=self.n_states).astype(np.int64)

    def subset(self, index: ArrayLike) -> Dataset:
        """The samples at ``index`` (an integer or boolean array), sharing the policies."""
        idx = np.asarray(index)
        return Dataset(
            states=self.states[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            next_states=self.next_states[idx],
            behaviour_prob=self.behaviour_prob[idx],
            policies=self.policies,
            policy_index=self.policy_index[idx],
            chain=self.chain[idx],
            n_states=self.n_states,
            n_actions=self.n_actions,
            reward_noise=self.reward_noise,
            action_counts=self.action_counts,
            terminal=self.terminal_flags[idx],
        )

    @property
    def terminal_flags(self) -> NDArray[np.bool_]:
        """``terminal`` as a bool array (N,)."""
        assert self.terminal is not None  # set by __post_init__
        return self.terminal

    def terminal_states(self) -> NDArray[np.int64]:
        """States reached by a terminal transition and never left in the data: (k,) sorted.

        A planner treats them as absorbing with zero reward (V = 0): nothing was observed
        after them, because the environment ended the episode there.
        """
        reached = np.unique(self.next_states[self.terminal_flags])
        return reached[np.bincount(self.states, minlength=self.n_states)[reached] == 0]

    @property
    def ends_in_visited_states(self) -> bool:
        """Whether some terminal transition ends in a state the data also leaves (the end of
        an episode is then a property of the transition, not of its next state)."""
        reached = np.unique(self.next_states[self.terminal_flags])
        return bool((np.bincount(self.states, minlength=self.n_states)[reached] > 0).any())

    def with_end_state(self) -> Dataset:
        """The same transitions with one more state, |S|, that every terminal one leads to.

        A model fitted to it sends the probability of ending the episode to state |S|,
        which a planner makes absorbing with zero reward: termination per transition, as
        it happened, even where episodes end in states that are visited mid-episode too.
        """
        nxt = np.where(self.terminal_flags, self.n_states, self.next_states)
        pols = self.policies
        if pols.shape[0]:
            pad = np.broadcast_to(pols[:, :1], (pols.shape[0], 1, *pols.shape[2:]))
            pols = np.concatenate([pols, pad], axis=1)  # any policy in the end state
        else:
            pols = np.zeros((0, self.n_states + 1, *pols.shape[2:]))
        return Dataset(
            states=self.states,
            actions=self.actions,
            rewards=self.rewards,
            next_states=nxt,
            behaviour_prob=self.behaviour_prob,
            policies=pols,
            policy_index=self.policy_index,
            chain=self.chain,
            n_states=self.n_states + 1,
            n_actions=self.n_actions,
            reward_noise=self.reward_noise,
            action_counts=self.action_counts,
            terminal=self.terminal_flags,
        )

    def concatenate(self, other: Dataset) -> Dataset:
        """This dataset followed by ``other`` (e.g. a new episode); policies are appended."""
        if not isinstance(other, Dataset):
            raise TypeError(f"Can only concatenate a Dataset. Got {type(other).__name__}.")
        if (other.n_states, other.action_shape) != (self.n_states, self.action_shape):
            raise ValueError(
                "Datasets with different |S|, n or |U| cannot be concatenated: "
                f"{self.n_states} states x {self.action_shape} against {other.n_states} x "
                f"{other.action_shape}."
            )
        noise = self.reward_noise if self.reward_noise == other.reward_noise else "unknown"
        offset = self.policies.shape[0]
        return Dataset(
            states=np.concatenate([self.states, other.states]),
            actions=np.concatenate([self.actions, other.actions]),
            rewards=np.concatenate([self.rewards, other.rewards]),
            next_states=np.concatenate([self.next_states, other.next_states]),
            behaviour_prob=np.concatenate([self.behaviour_prob, other.behaviour_prob]),
            policies=np.concatenate([self.policies, other.policies]),
            policy_index=np.concatenate(
                [
                    self.policy_index,
                    np.where(other.policy_index >= 0, other.policy_index + offset, -1),
                ]
            ),
            chain=np.concatenate([self.chain, other.chain + (self.chain.max(initial=-1) + 1)]),
            n_states=self.n_states,
            n_actions=self.n_actions,
            reward_noise=noise,
            action_counts=self.action_counts,
            terminal=np.concatenate([self.terminal_flags, other.terminal_flags]),
        )
