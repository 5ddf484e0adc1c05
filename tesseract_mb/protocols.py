"""Where the pipeline's stages meet: the `Model` and `Environment` protocols, and batched
evaluation in CP form.

A **model** is what the estimators return and what the planner and the theory consume
(DESIGN.md, "Interfaces"): for every state s, the reward tensor R(s) over joint actions (an
order-n tensorly ``CPTensor``) and the transition tensor P(s) (order n + 1, the next state as
the last mode), a discount, and batched evaluation at sampled (state, joint action) pairs.
The true `tesseract_mb.mmdp.MMDP`, the fitted
`tesseract_mb.estimators.model.CPModel`, the tabular
`tesseract_mb.estimators.tabular.TabularModel` and the convex
`tesseract_mb.estimators.convex.SquareDealModel` all satisfy it; the last two convert
their own sparse / dense estimates to CP form exactly, and also expose that native form as
``native_rewards`` / ``native_transitions``, which distance computations use because they
are exact there.

The helpers `cp_reward_at` and `cp_next_state_probs` evaluate per-state CP tensors at a
batch of samples in O(N n k) (one stable sort by state, then `tesseract_mb.cp.evaluate`
per state), never forming the |U|^n joint actions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .cp import CPTensor, cp_shape, evaluate, evaluate_fibers

__all__ = [
    "CPModelMixin",
    "Environment",
    "Model",
    "by_state",
    "check_batch",
    "cp_next_state_probs",
    "cp_reward_at",
]


@runtime_checkable
class Model(Protocol):
    """Per-state R(s) and P(s) as CP tensors, a discount and batched evaluation.

    Attributes
    ----------
    rewards : sequence of CPTensor
        R(s) for every state, order n, shape ``action_shape``.
    transitions : sequence of CPTensor
        P(s) for every state, order n + 1, shape ``(*action_shape, n_states)``.
    gamma : float or None
        The discount; None for a model fitted from logs without one (planners then need
        ``gamma=``).
    n_states : int
    action_shape : tuple of int
        (|U_1|, ..., |U_n|).

    Methods
    -------
    reward_at(states, actions)
        R(s_j)(u_j) for a batch: (N,).
    next_state_probs(states, actions)
        P(s_j)(u_j, .) for a batch: (N, |S|). For an estimate these are its rows as fitted
        (they sum to one for the CP estimators, but entries may be slightly negative).
    """

    @property
    def rewards(self) -> Sequence[CPTensor]: ...

    @property
    def transitions(self) -> Sequence[CPTensor]: ...

    @property
    def gamma(self) -> float | None: ...

    @property
    def n_states(self) -> int: ...

    @property
    def action_shape(self) -> tuple[int, ...]: ...

    def reward_at(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]: ...

    def next_state_probs(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]: ...


@runtime_checkable
class Environment(Protocol):
    """A batch of n parallel episodes of a discrete multi-agent environment.

    The multi-agent, batched analogue of Gymnasium's ``Env`` and PettingZoo's
    ``ParallelEnv`` (DESIGN.md, "Interfaces"): what Algorithm 1 and the sampler act on.
    States are integers 0..|S|-1, joint actions rows of per-agent integers.

    Attributes
    ----------
    n_states, n_agents : int
    action_shape : tuple of int
        (|U_1|, ..., |U_n|).
    states : int array (n,)
        The current state of every episode (after any automatic restart).

    Methods
    -------
    reset(*, n, rng)
        Start n episodes; returns their states (n,). ``rng`` drives every later step.
    step(actions)
        Apply one joint action (n, agents) per episode; returns the team rewards (n,), the
        next states (n,) and ``done`` (n,): True where the environment ended the episode
        (the next state is terminal; the episode then restarts by itself, so ``states``
        already holds its new start). Time limits are the caller's (Algorithm 1's episode
        length), not ``done``. An environment that can also end episodes by its own time
        limit says which in an attribute ``truncated`` (n,) after the step.
    """

    @property
    def n_states(self) -> int: ...

    @property
    def n_agents(self) -> int: ...

    @property
    def action_shape(self) -> tuple[int, ...]: ...

    @property
    def states(self) -> NDArray[np.int64]: ...

    def reset(self, *, n: int, rng: np.random.Generator) -> NDArray[np.int64]: ...

    def step(
        self, actions: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]: ...


def check_batch(
    states: ArrayLike, actions: ArrayLike, n_states: int, action_shape: tuple[int, ...]
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Validate a batch of states (N,) and joint actions (N, n) against a model's sizes."""
    st = np.asarray(states)
    ac = np.asarray(actions)
    n = len(action_shape)
    if st.ndim != 1 or ac.ndim != 2 or ac.shape != (st.shape[0], n):
        raise ValueError(
            f"'states' must have shape (N,) and 'actions' shape (N, {n}). "
            f"Got {st.shape} and {ac.shape}."
        )
    if st.size and (
        not np.issubdtype(st.dtype, np.integer) or st.min() < 0 or st.max() >= n_states
    ):
        raise ValueError(f"'states' must hold integers in [0, {n_states - 1}].")
    if ac.size and (
        not np.issubdtype(ac.dtype, np.integer)
        or ac.min() < 0
        or np.any(ac >= np.array(action_shape))
    ):
        raise ValueError(
            "'actions' must hold integers in [0, |U_i| - 1] for agent i, with |U_i| = "
            f"{action_shape}."
        )
    return st.astype(np.intp, copy=False), ac.astype(np.intp, copy=False)


def _by_state(states: NDArray[np.intp], n_states: int) -> list[NDArray[np.intp]]:
    """The sample indices of every state (one stable sort)."""
    order = np.argsort(states, kind="stable")
    bounds = np.searchsorted(states[order], np.arange(n_states + 1))
    return [order[bounds[s] : bounds[s + 1]] for s in range(n_states)]


def by_state(
    states: NDArray[np.intp],
    actions: NDArray[np.intp],
    n_states: int,
    per_state: Callable[[int, NDArray[np.intp]], NDArray[np.float64]],
    width: int | None = None,
) -> NDArray[np.float64]:
    """Evaluate ``per_state(s, actions of the samples in s)`` for every state of a batch.

    One stable sort groups the samples; the result has shape (N,) or (N, ``width``).
    """
    out = np.empty(states.shape[0] if width is None else (states.shape[0], width))
    for s, idx in enumerate(_by_state(states, n_states)):
        if idx.size:
            out[idx] = per_state(s, actions[idx])
    return out


def cp_reward_at(
    rewards: Sequence[CPTensor], states: NDArray[np.intp], actions: NDArray[np.intp]
) -> NDArray[np.float64]:
    """R(s_j)(u_j) from per-state CP tensors, for validated integer batches: (N,)."""
    return by_state(states, actions, len(rewards), lambda s, a: evaluate(rewards[s], a))


def cp_next_state_probs(
    transitions: Sequence[CPTensor], states: NDArray[np.intp], actions: NDArray[np.intp]
) -> NDArray[np.float64]:
    """P(s_j)(u_j, .) from per-state order-(n+1) CP tensors: (N, |S|)."""
    ns = len(transitions)
    return by_state(
        states, actions, ns, lambda s, a: evaluate_fibers(transitions[s], a, mode=-1), ns
    )


class CPModelMixin:
    """`Model`'s sizes and batched evaluation for a class with per-state ``rewards`` and
    ``transitions`` CP tensors (the planner's and the estimators' models share it)."""

    rewards: Sequence[CPTensor]
    transitions: Sequence[CPTensor]

    @property
    def n_states(self) -> int:
        """|S|."""
        return len(self.rewards)

    @property
    def action_shape(self) -> tuple[int, ...]:
        """(|U_1|, ..., |U_n|)."""
        return cp_shape(self.rewards[0])

    def reward_at(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """R(s_j)(u_j) for a batch: (N,), O(N n k)."""
        st, ac = check_batch(states, actions, self.n_states, self.action_shape)
        return cp_reward_at(self.rewards, st, ac)

    def next_state_probs(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """P(s_j)(u_j, .) for a batch, as the tensors give them: (N, |S|)."""
        st, ac = check_batch(states, actions, self.n_states, self.action_shape)
        return cp_next_state_probs(self.transitions, st, ac)
