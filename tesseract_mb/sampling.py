"""Sampling transitions from an MMDP with many parallel chains, and datasets on disk.

`sample_transitions` runs ``n_chains`` Markov chains side by side under a factorised
behaviour policy: each step draws every chain's joint action, reward and next state in a few
vectorised operations (O(C n (|U| + k) + C k |S|) for C chains), so the Python loop is over
time steps only, never over samples or joint actions. The recorded columns (DESIGN.md,
"Sampler") are state, actions, reward, next state and the behaviour probability
pi(u_t | s_t) that importance weighting needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm.auto import tqdm

from ._io import atomic_write, open_npz
from ._validation import (
    NONE,
    PATH,
    SEED,
    Checked,
    Flag,
    Instance,
    Int,
    Options,
    Real,
    as_array,
    as_generator,
    check_choice,
    check_int,
    check_memory,
    validate_params,
)
from .mmdp import MMDP, draw_categorical
from .policies import action_counts_of, check_policy, cumulative_policy

__all__ = [
    "DATASET_NOISES",
    "REWARD_NOISES",
    "Dataset",
    "load_dataset",
    "sample_transitions",
    "save_dataset",
]

#: Largest number of states a dataset declares: every policy it holds is an (|S|, n, |U|)
#: array.
MAX_STATES = 10**8

#: Burn-in steps (each a step of every chain) `sample_transitions` accepts: a step costs
#: about 0.1 ms even for two agents (1 ms at n = 10 with 1000 chains), so more would run for
#: minutes, and the chains mix long before (the generated MMDPs' floor min_prob).
MAX_BURN_IN = 10**5
#: Largest burn-in in transitions (burn_in * n_chains): 0.3 us each at n = 2, 1.3 us at
#: n = 10 (measured with 10^5 chains), so at most about 30 s of discarded steps.
MAX_BURN_IN_TRANSITIONS = 2 * 10**7

REWARD_NOISES: tuple[str, ...] = ("bernoulli", "gaussian", "none")
#: Largest |S| and per-agent |U_i| a dataset may declare: models hold arrays of these sizes
#: (next-state factors are |S| long per component, factors |U_i| long), never their product.
MAX_STATES = 100_000
MAX_ACTIONS = 1_000_000
#: An inferred size (largest label + 1) above this many times the distinct labels seen, and
#: above `INFER_MIN`, is refused: a stray label would otherwise size every model array.
INFER_SLACK = 64
INFER_MIN = 1024
#: How a dataset's rewards were observed: a sampler noise, or "unknown" for logged data.
DATASET_NOISES: tuple[str, ...] = (*REWARD_NOISES, "unknown")

DATASET_FORMAT = "tesseract-mb/dataset"
DATASET_FORMAT_VERSION = 1


def _ro(a: ArrayLike, dtype: Any) -> NDArray[Any]:
    src = np.asarray(a)
    if np.dtype(dtype).kind == "i" and src.size and src.dtype.kind not in "iu":
        raise TypeError(f"expected integers, got dtype {src.dtype}")
    out = np.array(src, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


def _state_count(st: NDArray[np.int64], nx: NDArray[np.int64], n_states: int | None, f: str) -> int:
    """|S| of logged states and next states: given (every state below it), or inferred."""
    for name, arr in (("states", st), ("next_states", nx)):
        _check_non_negative(arr, name, f)
    if n_states is None:
        _check_inferred(np.concatenate([st, nx]), "'states' / 'next_states'", "n_states", f)
        return int(max(st.max(), nx.max())) + 1
    ns = check_int(n_states, "n_states", low=1, high=MAX_STATES, func=f)
    for name, arr in (("states", st), ("next_states", nx)):
        _check_below(arr, ns, name, f, what="n_states")
    return ns


def _action_counts(ac: NDArray[np.int64], n_actions: Any, f: str) -> tuple[int, ...]:
    """Every agent's |U_i| of logged joint actions: given (every action below it), or inferred."""
    n_agents = ac.shape[1]
    for i in range(n_agents):
        _check_non_negative(ac[:, i], "actions", f, agent=i)
    if n_actions is None:
        for i in range(n_agents):
            _check_inferred(ac[:, i], "'actions'", "n_actions", f, agent=i)
        return tuple(int(c) + 1 for c in ac.max(axis=0))
    counts = action_counts_of(n_agents, n_actions, f)
    for i in range(n_agents):
        _check_below(ac[:, i], counts[i], "actions", f, what="n_actions", agent=i)
    return counts


def _behaviour_column(behaviour_prob: Any, n_rows: int, f: str) -> NDArray[np.float64]:
    """Logged behaviour probabilities, checked to lie in (0, 1]; NaN where not logged."""
    if behaviour_prob is None:
        return np.full(n_rows, np.nan)
    prob = _float_column(behaviour_prob, "behaviour_prob", f, rows=n_rows)
    bad = np.flatnonzero((prob <= 0) | (prob > 1))
    if bad.size:
        raise ValueError(
            f"The 'behaviour_prob' parameter of {f} must hold probabilities in (0, 1]. "
            f"Got {prob[bad[0]]!r} at index {bad[0]}."
        )
    return prob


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


def _int_column(
    value: ArrayLike,
    name: str,
    func: str,
    *,
    ndim: int = 1,
    rows: int | None = None,
) -> NDArray[np.int64]:
    """An integer array of ``ndim`` dimensions (and ``rows`` rows); integral floats accepted.

    Ranges are checked by the caller (episode ids may be negative, states may not).
    """
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"The {name!r} parameter of {func} must be an integer array.") from exc
    if arr.ndim != ndim or (rows is not None and arr.shape[0] != rows):
        want = f"({rows if rows is not None else 'N'},{' n' if ndim == 2 else ''})"
        raise ValueError(
            f"The {name!r} parameter of {func} must have shape {want}. Got {arr.shape} instead."
        )
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64)
    if arr.dtype.kind == "b" or arr.dtype.kind not in "f":
        if arr.size == 0:
            return arr.astype(np.int64)
        raise TypeError(
            f"The {name!r} parameter of {func} must hold integers. Got dtype {arr.dtype}."
        )
    flat = arr.reshape(arr.shape[0], -1)
    bad = ~np.isfinite(flat) | (flat != np.round(flat))
    if bad.any():
        row, col = np.argwhere(bad)[0]
        where = f" (agent {col})" if ndim == 2 else ""
        raise ValueError(
            f"The {name!r} parameter of {func} must hold integers. Got {flat[row, col]!r} at "
            f"index {row}{where}."
        )
    return arr.astype(np.int64)


def _float_column(value: ArrayLike, name: str, func: str, *, rows: int) -> NDArray[np.float64]:
    arr = as_array(value, name, func)
    if arr.dtype.kind not in "iuf" or arr.ndim != 1 or arr.shape[0] != rows:
        raise TypeError(
            f"The {name!r} parameter of {func} must be a 1-d array of {rows} numbers. "
            f"Got a {arr.dtype} array of shape {arr.shape} instead."
        )
    out = arr.astype(float)
    bad = np.flatnonzero(~np.isfinite(out))
    if bad.size:
        raise ValueError(
            f"The {name!r} parameter of {func} must be finite. Got {out[bad[0]]!r} at index "
            f"{bad[0]}."
        )
    return out


def _check_inferred(
    values: NDArray[np.int64], name: str, size: str, func: str, *, agent: int | None = None
) -> None:
    """Refuse a size inferred from a stray label: far more than the distinct labels seen."""
    top = int(values.max()) + 1
    distinct = int(np.unique(values).size)
    if top > max(INFER_MIN, INFER_SLACK * distinct):
        who = f" of agent {agent}" if agent is not None else ""
        raise ValueError(
            f"The {name} data{who} of {func} hold {top - 1} but only {distinct} "
            f"distinct values: the inferred {size}={top} would size every model array. Number "
            f"them 0..k-1, or give {size} explicitly."
        )


def _check_non_negative(
    arr: NDArray[np.int64], name: str, func: str, *, agent: int | None = None
) -> None:
    bad = np.flatnonzero(arr < 0)
    if bad.size:
        who = f" (agent {agent})" if agent is not None else ""
        raise ValueError(
            f"The {name!r} parameter of {func} must hold non-negative integers. Got "
            f"{arr[bad[0]]} at index {bad[0]}{who}."
        )


def _check_below(
    arr: NDArray[np.int64],
    limit: int,
    name: str,
    func: str,
    *,
    what: str,
    agent: int | None = None,
) -> None:
    bad = np.flatnonzero(arr >= limit)
    if bad.size:
        who = f" of agent {agent}" if agent is not None else ""
        raise ValueError(
            f"The {name!r} parameter{who} of {func} must hold integers in [0, {limit - 1}] "
            f"({what}={limit}). Got {arr[bad[0]]} at index {bad[0]}."
        )


#: Largest Gaussian reward noise (rewards lie in [0, 1]; far above, the data is only noise
#: and the estimators' moments overflow).
MAX_NOISE_SCALE = 1e6


@validate_params(
    mmdp=Instance(MMDP, "an MMDP"),
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions"),
    n_samples=Int(1),
    n_chains=(Int(1), NONE),
    burn_in=Int(0, MAX_BURN_IN),
    reward_noise=Options(REWARD_NOISES),
    noise_scale=Real(0.0, MAX_NOISE_SCALE),
    initial_states=Checked("n_chains integers in [0, |S| - 1], or None"),
    rng=SEED,
    progress=Flag(),
)
def sample_transitions(
    mmdp: MMDP,
    policy: ArrayLike,
    n_samples: int,
    *,
    n_chains: int | None = None,
    burn_in: int = 100,
    reward_noise: str = "bernoulli",
    noise_scale: float = 0.1,
    initial_states: ArrayLike | None = None,
    rng: int | np.random.Generator | None = None,
    progress: bool = False,
) -> Dataset:
    """Sample ``n_samples`` transitions from ``n_chains`` parallel chains under ``policy``.

    Parameters
    ----------
    mmdp : MMDP
    policy : array (|S|, n, |U|)
        Factorised behaviour policy.
    n_samples : int >= 1
        N, the number of recorded transitions (time-major: step t of every chain, then t+1).
    n_chains : int >= 1, default min(N, 1000)
    burn_in : int >= 0, default 100
        Unrecorded steps before recording (the proof's t_mix term).
    reward_noise : {"bernoulli", "gaussian", "none"}, default "bernoulli"
        Observed reward: Bernoulli(R(s, u)) (stays in {0, 1}), R + noise_scale N(0, 1), or R.
    noise_scale : float >= 0, default 0.1
        Standard deviation of the Gaussian noise.
    initial_states : int array (n_chains,), optional
        Default: uniform over states.
    rng : int, Generator or None
    progress : bool, default False
        Show a progress bar on stderr.

    Returns
    -------
    Dataset

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, uniform_policy
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> d = sample_transitions(m, uniform_policy(2, 3, 4), 500, rng=1)
    >>> d.n_samples, d.actions.shape
    (500, (500, 3))
    """
    ns, n, nu = mmdp.n_states, mmdp.n_agents, mmdp.n_actions
    pi = check_policy(policy, n_states=ns, action_counts=mmdp.action_shape)
    chains = min(n_samples, 1000) if n_chains is None else n_chains
    _check_sampling_size(n_samples, chains, burn_in, n)
    gen = as_generator(rng)
    state = _initial_states(initial_states, chains, ns, gen)
    cum_pi = cumulative_policy(pi, mmdp.action_shape)

    def step(s: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        acts = draw_categorical(cum_pi[s], gen.random((s.shape[0], n)))
        return acts, mmdp.sample_next_states(s, acts, gen)

    n_steps = math.ceil(n_samples / chains)
    states, actions, nexts = _run_chains(step, state, burn_in, n_steps, n, progress)
    states, actions, nexts = states[:n_samples], actions[:n_samples], nexts[:n_samples]
    # All the reward noise at once, after the trajectories (the streams of earlier versions).
    rewards = mmdp.observe_rewards(states, actions, gen, noise=reward_noise, scale=noise_scale)
    return _under_policy(
        pi,
        states,
        actions,
        rewards,
        nexts,
        chain=np.tile(np.arange(chains), n_steps)[:n_samples],
        n_states=ns,
        n_actions=nu,
        reward_noise=reward_noise,
        action_counts=mmdp.action_shape,
    )


def _under_policy(
    pi: NDArray[np.float64],
    states: NDArray[np.int64],
    actions: NDArray[np.int64],
    rewards: NDArray[np.float64],
    next_states: NDArray[np.int64],
    **fields: Any,
) -> Dataset:
    """The `Dataset` of transitions drawn under one factorised policy ``pi``: each sample's
    behaviour probability prod_i pi_i(u_i | s), and ``pi`` as its only policy.

    ``fields`` are the other `Dataset` fields (chain, n_states, n_actions, ...).
    """
    agents = np.arange(actions.shape[1])[None, :]
    return Dataset(
        states=states,
        actions=actions,
        rewards=rewards,
        next_states=next_states,
        behaviour_prob=pi[states[:, None], agents, actions].prod(axis=1),
        policies=pi[None],
        policy_index=np.zeros(states.shape[0], np.int64),
        **fields,
    )


def _check_sampling_size(n_samples: int, chains: int, burn_in: int, n_agents: int) -> None:
    """Refuse a burn-in or a dataset too large before drawing anything."""
    f = "sample_transitions"
    if burn_in * chains > MAX_BURN_IN_TRANSITIONS:
        raise ValueError(
            f"{f}: 'burn_in' ({burn_in}) steps of n_chains={chains} chains are "
            f"{burn_in * chains:.3g} discarded transitions; at most "
            f"{MAX_BURN_IN_TRANSITIONS:.0e} (fewer chains or a shorter burn-in)."
        )
    # the dataset's arrays: states, actions (n), rewards, next states, behaviour
    # probabilities, policy index and chain, 8 bytes each, and as much again while drawing
    size = math.ceil(n_samples / chains) * chains
    check_memory(
        2 * 8 * (n_agents + 6) * size,
        f"n_samples={n_samples} in n_chains={chains} chains ({size} samples, a whole step of "
        "every chain)",
        f,
    )


def _initial_states(
    initial_states: ArrayLike | None, chains: int, ns: int, gen: np.random.Generator
) -> NDArray[np.int64]:
    """The chains' first states: given (checked), or uniform over the states."""
    if initial_states is None:
        return gen.integers(0, ns, size=chains)
    state = np.asarray(initial_states)
    if (
        state.shape != (chains,)
        or not np.issubdtype(state.dtype, np.integer)
        or (state.min() < 0 or state.max() >= ns)
    ):
        raise ValueError(
            f"The 'initial_states' parameter of sample_transitions must be {chains} integers "
            f"in [0, {ns - 1}]."
        )
    return state.astype(np.int64)


def _run_chains(
    step: Callable[[NDArray[np.int64]], tuple[NDArray[np.int64], NDArray[np.int64]]],
    state: NDArray[np.int64],
    burn_in: int,
    n_steps: int,
    n_agents: int,
    progress: bool,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """``burn_in`` unrecorded steps of every chain, then ``n_steps`` recorded ones
    (time-major): the states, joint actions and next states."""
    chains = state.shape[0]
    bar = tqdm(
        total=burn_in + n_steps, desc="sampling", unit="step", disable=not progress, leave=False
    )
    for _ in range(burn_in):
        _, state = step(state)
        bar.update()
    size = n_steps * chains
    states = np.empty(size, dtype=np.int64)
    actions = np.empty((size, n_agents), dtype=np.int64)
    nexts = np.empty(size, dtype=np.int64)
    for t in range(n_steps):
        rows = slice(t * chains, (t + 1) * chains)
        acts, nxt = step(state)
        states[rows], actions[rows], nexts[rows] = state, acts, nxt
        state = nxt
        bar.update()
    bar.close()
    return states, actions, nexts


_DATASET_FIELDS = (
    "states",
    "actions",
    "rewards",
    "next_states",
    "behaviour_prob",
    "policies",
    "policy_index",
    "chain",
)


@validate_params(
    dataset=Instance(Dataset, "a Dataset"),
    path=PATH,
)
def save_dataset(dataset: Dataset, path: str | Path) -> Path:
    """Save to one ``.npz`` file (temporary file, then rename)."""
    arrays: dict[str, Any] = {name: getattr(dataset, name) for name in _DATASET_FIELDS}
    arrays.update(
        format=np.array(DATASET_FORMAT),
        format_version=np.array(DATASET_FORMAT_VERSION),
        n_states=np.array(dataset.n_states),
        n_actions=np.array(dataset.n_actions),
        action_counts=np.array(dataset.action_shape, dtype=np.int64),
        reward_noise=np.array(dataset.reward_noise),
        terminal=dataset.terminal_flags,
    )
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


@validate_params(path=PATH)
def load_dataset(path: str | Path) -> Dataset:
    """Load and validate a dataset saved by `save_dataset` (no pickles are read)."""
    data = open_npz(path, DATASET_FORMAT, DATASET_FORMAT_VERSION, "dataset")
    missing = [
        k for k in (*_DATASET_FIELDS, "n_states", "n_actions", "reward_noise") if k not in data
    ]
    if missing:
        raise ValueError(f"Dataset file {str(path)!r} is missing the fields {missing}.")
    for key in ("n_states", "n_actions", "reward_noise"):
        if data[key].shape != ():
            raise ValueError(
                f"Dataset file {str(path)!r} is invalid: the field {key!r} must be a scalar. "
                f"Got shape {data[key].shape}."
            )
    terminal = data.get("terminal")  # absent from files written before it existed
    if terminal is not None and terminal.dtype != bool:
        raise ValueError(
            f"Dataset file {str(path)!r} is invalid: the field 'terminal' must be a bool "
            f"array. Got {terminal.dtype}."
        )
    counts = data.get("action_counts")  # absent from files written before it existed
    if counts is not None and (counts.ndim != 1 or counts.dtype.kind not in "iu"):
        raise ValueError(
            f"Dataset file {str(path)!r} is invalid: the field 'action_counts' must be a 1-d "
            f"integer array. Got a {counts.dtype} array of shape {counts.shape}."
        )
    if data["states"].size == 0:
        raise ValueError(
            f"Dataset file {str(path)!r} holds no transitions; a dataset needs at least one."
        )
    try:
        # .item() hands Dataset the stored Python scalar, so its type checks apply (a size of
        # 3.5, "3" or True is rejected instead of being truncated or coerced by int()).
        return Dataset(
            **{name: data[name] for name in _DATASET_FIELDS},
            n_states=data["n_states"].item(),
            n_actions=data["n_actions"].item(),
            reward_noise=data["reward_noise"].item(),
            action_counts=None if counts is None else tuple(counts.tolist()),
            terminal=terminal,
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Dataset file {str(path)!r} is invalid: {exc}") from exc
