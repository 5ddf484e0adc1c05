"""Factorised policies: pi(u | s) = prod_i pi_i(u_i | s), stored as an array (|S|, n, |U|).

A factorised policy is a rank-1 tensor over joint actions in every state, so every quantity
the planner and the sampler need (the joint probability of sampled joint actions, the state
chain P^pi, the expected reward R^pi) costs O(n |U| k) per state through CP inner products,
never |U|^n.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import (
    NONE,
    SEED,
    Checked,
    Instance,
    Int,
    Real,
    approx,
    as_array,
    as_generator,
    as_real,
    check_float,
    check_int,
    check_param,
    gib,
    validate_params,
)
from .cp import inner_rank1
from .mmdp import MMDP

__all__ = [
    "action_counts_of",
    "check_policy",
    "deterministic_policy",
    "expected_rewards",
    "joint_probability",
    "mix_policies",
    "random_policy",
    "state_transition_matrix",
    "stationary_distribution",
    "uniform_policy",
]

POLICY_TOL = 1e-9
#: Entries (|S| n |U|, 8 bytes each: 0.75 GiB) a policy constructor builds, checked before any.
MAX_POLICY_ENTRIES = 10**8

_POLICY = "an (|S|, n, |U|) array of per-agent distributions"
_COUNTS = "an int >= 1 or a sequence of ints >= 1 (one per agent)"


@validate_params(
    policy=Checked(_POLICY),
    n_states=(Int(1), NONE),
    n_agents=(Int(1), NONE),
    n_actions=(Int(1), NONE),
    action_counts=Checked("a non-empty sequence of ints >= 1 (one per agent), or None"),
    name=Instance(str, "a str"),
)
def check_policy(
    policy: ArrayLike,
    *,
    n_states: int | None = None,
    n_agents: int | None = None,
    n_actions: int | None = None,
    action_counts: Sequence[int] | None = None,
    name: str = "policy",
) -> NDArray[np.float64]:
    """Validate a factorised policy array of shape (|S|, n, |U|) and return it as floats.

    Every ``policy[s, i]`` must be a distribution over agent i's actions: finite,
    non-negative and summing to one (to 1e-9). With ``action_counts`` (|U_1|, ..., |U_n|),
    agents may have fewer actions than |U| = max_i |U_i|: the padding
    ``policy[s, i, |U_i|:]`` must be zero.
    """
    if action_counts is not None:
        counts = _check_counts(action_counts)
        n_agents, n_actions = len(counts), max(counts)
    pi = as_real(policy, name)
    want = (n_states, n_agents, n_actions)
    if pi.ndim != 3 or any(w is not None and w != g for w, g in zip(want, pi.shape, strict=True)):
        shown = "(" + ", ".join("*" if w is None else str(w) for w in want) + ")"
        given = {"n_states": n_states}
        if action_counts is not None:
            given["action_counts"] = tuple(counts)
        else:
            given.update(n_agents=n_agents, n_actions=n_actions)
        sizes = ", ".join(f"{k}={v}" for k, v in given.items() if v is not None)
        raise ValueError(
            f"The {name!r} parameter must have shape {shown} (|S|, n, |U|"
            + (f"; {sizes}" if sizes else "")
            + f"). Got {pi.shape} instead."
        )
    if not np.all(np.isfinite(pi)):
        raise ValueError(f"The {name!r} parameter contains NaN or infinity.")
    if pi.size and pi.min() < 0:
        s, i, a = np.unravel_index(np.argmin(pi), pi.shape)
        raise ValueError(
            f"The {name!r} parameter must hold probabilities: {name}[{s}, {i}, {a}] = "
            f"{pi[s, i, a]:.6g} is negative."
        )
    if action_counts is not None and pi.size:
        pad = np.arange(pi.shape[2])[None, :] >= np.array(counts)[:, None]  # (n, |U|)
        if np.any(pi[:, pad] != 0):
            s, j = np.argwhere(pi[:, pad] != 0)[0]
            i, a = np.argwhere(pad)[j]
            raise ValueError(
                f"The {name!r} parameter gives agent {i} ({counts[i]} actions) probability "
                f"{pi[s, i, a]:.6g} of action {a} in state {s}; actions past an agent's own "
                "count must have probability zero."
            )
    dev = np.abs(pi.sum(axis=2) - 1.0)
    if dev.size and dev.max() > POLICY_TOL:
        s, i = np.unravel_index(np.argmax(dev), dev.shape)
        raise ValueError(
            f"The {name!r} parameter must hold distributions: every {name}[s, i] must sum to "
            f"one over actions: {name}[{s}, {i}] sums to {pi[s, i].sum():.12g}."
        )
    return pi


def _check_counts(action_counts: Any) -> tuple[int, ...]:
    """check_policy's ``action_counts`` as a tuple of ints (a clear error otherwise)."""
    f = "check_policy"
    allowed = "a non-empty sequence of ints >= 1 (one per agent), or None"
    if isinstance(action_counts, str | bytes) or not isinstance(
        action_counts, Sequence | np.ndarray
    ):
        raise TypeError(
            f"The 'action_counts' parameter of {f} must be {allowed}. "
            f"Got {action_counts!r} instead."
        )
    counts = tuple(check_param(c, "action_counts", Int(1), f) for c in action_counts)
    if not counts:
        raise ValueError(
            f"The 'action_counts' parameter of {f} must be {allowed}. "
            f"Got {action_counts!r} instead."
        )
    return counts


def _check_size(shape: tuple[int, int, int], sizes: str, func: str) -> None:
    """Refuse a policy of more than `MAX_POLICY_ENTRIES` entries, before allocating it."""
    entries = shape[0] * shape[1] * shape[2]
    if entries > MAX_POLICY_ENTRIES:
        raise ValueError(
            f"{func}: {sizes} make a policy of {approx(entries)} entries ({gib(8 * entries)} "
            f"GiB); at most {MAX_POLICY_ENTRIES:.0e} are built."
        )


def _counts_within(ns: int, n_agents: int, n_actions: Any, func: str) -> tuple[int, ...]:
    """The per-agent counts of a policy constructor, its size checked before any allocation
    (the counts tuple itself has n_agents entries, so n_agents is bounded first)."""
    if ns * n_agents > MAX_POLICY_ENTRIES:
        raise ValueError(
            f"{func}: n_states={ns} and n_agents={n_agents} make {approx(ns * n_agents)} "
            f"per-agent distributions, more than the {MAX_POLICY_ENTRIES:.0e} policy entries "
            "built at most."
        )
    counts = action_counts_of(n_agents, n_actions, func)
    u = max(counts)
    what = f"n_actions={u}" if len(set(counts)) == 1 else f"max(n_actions)={u}"
    _check_size((ns, n_agents, u), f"n_states={ns}, n_agents={n_agents} and {what}", func)
    return counts


def action_counts_of(n_agents: int, n_actions: int | Sequence[int], func: str) -> tuple[int, ...]:
    """(|U_1|, ..., |U_n|) from one count for every agent or a count per agent."""
    n = check_int(n_agents, "n_agents", low=1, func=func)
    if isinstance(n_actions, np.ndarray) and n_actions.ndim == 0:
        n_actions = n_actions.item()
    if isinstance(n_actions, numbers.Integral) and not isinstance(n_actions, bool):
        return (check_int(n_actions, "n_actions", low=1, func=func),) * n
    if isinstance(n_actions, str | bytes) or not isinstance(n_actions, Sequence | np.ndarray):
        raise TypeError(
            f"The 'n_actions' parameter of {func} must be an int or a sequence of {n} ints. "
            f"Got {n_actions!r} instead."
        )
    counts = tuple(check_int(c, "n_actions", low=1, func=func) for c in n_actions)
    if len(counts) != n:
        raise ValueError(
            f"The 'n_actions' parameter of {func} must hold one count per agent ({n}). "
            f"Got {len(counts)}."
        )
    return counts


def _padding(counts: tuple[int, ...]) -> NDArray[np.bool_]:
    """(n, |U|) mask of the real actions of every agent."""
    return np.arange(max(counts))[None, :] < np.array(counts)[:, None]


@validate_params(
    n_states=Int(1, MAX_POLICY_ENTRIES),
    n_agents=Int(1, MAX_POLICY_ENTRIES),
    n_actions=Checked(_COUNTS),  # and the policy's size, checked in the body
)
def uniform_policy(
    n_states: int, n_agents: int, n_actions: int | Sequence[int]
) -> NDArray[np.float64]:
    """Every agent picks each of its actions with probability 1/|U_i| in every state.

    ``n_actions`` is |U| for every agent, or one count per agent (the policy is then padded
    with zeros to the largest).

    Examples
    --------
    >>> uniform_policy(2, 3, 4).shape
    (2, 3, 4)
    >>> uniform_policy(1, 2, (2, 4))[0]
    array([[0.5 , 0.5 , 0.  , 0.  ],
           [0.25, 0.25, 0.25, 0.25]])
    """
    f = "uniform_policy"
    ns = n_states
    counts = _counts_within(ns, n_agents, n_actions, f)
    n, u = len(counts), max(counts)
    if len(set(counts)) == 1:
        return np.full((ns, n, u), 1.0 / u)
    row = np.where(_padding(counts), 1.0 / np.array(counts)[:, None], 0.0)
    return np.broadcast_to(row, (ns, n, u)).copy()


@validate_params(
    n_states=Int(1, MAX_POLICY_ENTRIES),
    n_agents=Int(1, MAX_POLICY_ENTRIES),
    n_actions=Checked(_COUNTS),  # and the policy's size, checked in the body
    delta=Real(0.0, 1.0),  # and at most 1 / |U|, checked in the body
    concentration=Real(0.0, low_open=True),
    rng=SEED,
)
def random_policy(
    n_states: int,
    n_agents: int,
    n_actions: int | Sequence[int],
    *,
    delta: float = 0.0,
    concentration: float = 1.0,
    rng: int | np.random.Generator | None = None,
) -> NDArray[np.float64]:
    """A random factorised policy with every action's probability at least ``delta``.

    ``pi_i(.|s) = delta + (1 - |U_i| delta) Dirichlet(concentration)``; ``delta`` lies in
    [0, 1/|U|] with |U| the largest action count (``delta = 1/|U|`` is the uniform policy
    when every agent has |U| actions). Theorem 2 asks the behaviour policy for such a floor.
    ``n_actions`` is |U| for every agent or one count per agent.
    """
    f = "random_policy"
    ns = n_states
    counts = _counts_within(ns, n_agents, n_actions, f)
    n, u = len(counts), max(counts)
    delta = check_float(delta, "delta", low=0.0, high=1.0 / u, func=f)
    gen = as_generator(rng)
    if len(set(counts)) == 1:
        pi = gen.dirichlet(np.full(u, concentration), size=(ns, n))
        pi *= 1.0 - u * delta  # in place: one (|S|, n, |U|) array at a time
        pi += delta
        pi /= pi.sum(axis=2, keepdims=True)
        return pi
    pi = np.zeros((ns, n, u))
    for i, c in enumerate(counts):
        d = gen.dirichlet(np.full(c, concentration), size=ns)
        p = delta + (1.0 - c * delta) * d
        pi[:, i, :c] = p / p.sum(axis=1, keepdims=True)
    return pi


@validate_params(actions=Checked("an integer array (|S|, n)"), n_actions=Checked(_COUNTS))
def deterministic_policy(actions: ArrayLike, n_actions: int | Sequence[int]) -> NDArray[np.float64]:
    """One action per agent per state: ``actions`` has shape (|S|, n), result (|S|, n, |U|).

    ``n_actions`` is |U| for every agent or one count per agent (|U| is then the largest).
    """
    f = "deterministic_policy"
    a = as_array(actions, "actions", "deterministic_policy")
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.integer) or 0 in a.shape:
        raise ValueError(
            "The 'actions' parameter of deterministic_policy must be an integer array of shape "
            f"(|S|, n) with |S|, n >= 1. Got {a.dtype} array of shape {a.shape}."
        )
    if isinstance(n_actions, numbers.Integral) and not isinstance(n_actions, bool):
        u = check_int(n_actions, "n_actions", low=1, func=f)
        _check_size((*a.shape, u), f"'actions' of shape {a.shape} and n_actions={u}", f)
        if a.size and (a.min() < 0 or a.max() >= u):
            raise ValueError(f"The 'actions' parameter must hold actions in [0, {u - 1}].")
        return _one_hot(a, u)
    counts = action_counts_of(max(a.shape[1], 1), n_actions, f)
    if a.shape[1] != len(counts):
        raise ValueError(
            f"The 'actions' parameter of {f} has {a.shape[1]} agents; 'n_actions' has "
            f"{len(counts)} counts."
        )
    if a.size and (a.min() < 0 or np.any(a >= np.array(counts))):
        raise ValueError(
            f"The 'actions' parameter of {f} must hold, for agent i, actions in "
            f"[0, n_actions[i] - 1] with n_actions = {counts}."
        )
    u = max(counts)
    _check_size((*a.shape, u), f"'actions' of shape {a.shape} and max(n_actions)={u}", f)
    return _one_hot(a, u)


def _one_hot(a: NDArray[np.integer], u: int) -> NDArray[np.float64]:
    """(|S|, n, u) with a one at ``a[s, i]``: O(|S| n u), never a u x u identity."""
    out = np.zeros((*a.shape, u))
    np.put_along_axis(out, a[..., None].astype(np.intp), 1.0, axis=-1)
    return out


@validate_params(
    policy=Checked(_POLICY),
    other=Checked("a policy array of the same shape as 'policy'"),
    weight=Real(0.0, 1.0),
)
def mix_policies(policy: ArrayLike, other: ArrayLike, weight: float) -> NDArray[np.float64]:
    """Per-agent mixture ``(1 - weight) policy + weight other`` (e.g. epsilon-greedy)."""
    pi = check_policy(policy)
    pj = check_policy(
        other, n_states=pi.shape[0], n_agents=pi.shape[1], n_actions=pi.shape[2], name="other"
    )
    return (1.0 - weight) * pi + weight * pj


def cumulative_policy(pi: NDArray[np.float64], counts: tuple[int, ...]) -> NDArray[np.float64]:
    """Per-agent cumulative action probabilities for inverse-CDF draws (``draw_categorical``).

    Every agent's last real action closes its distribution at exactly 1, so rounding can never
    draw an action past it (into the padding of an agent with fewer than |U| actions).
    """
    cum = np.cumsum(pi, axis=2)
    cum[:, np.arange(pi.shape[2])[None, :] >= np.array(counts)[:, None] - 1] = 1.0
    return cum


@validate_params(
    policy=Checked(_POLICY),
    states=Checked("an int array (N,) of states of the policy"),
    actions=Checked("an int array (N, n) of actions of the policy"),
)
def joint_probability(
    policy: ArrayLike, states: ArrayLike, actions: ArrayLike
) -> NDArray[np.float64]:
    """pi(u_j | s_j) = prod_i pi_i(u_{j,i} | s_j) for a batch: shape (N,), O(N n)."""
    pi = check_policy(policy)
    st = np.asarray(states)
    ac = np.asarray(actions)
    ns, n, u = pi.shape
    if st.ndim != 1 or ac.shape != (st.shape[0], n):
        raise ValueError(
            f"'states' must have shape (N,) and 'actions' shape (N, {n}). "
            f"Got {st.shape} and {ac.shape}."
        )
    if st.size and (not np.issubdtype(st.dtype, np.integer) or st.min() < 0 or st.max() >= ns):
        raise ValueError(f"'states' must hold integers in [0, {ns - 1}].")
    if ac.size and (not np.issubdtype(ac.dtype, np.integer) or ac.min() < 0 or ac.max() >= u):
        raise ValueError(f"'actions' must hold integers in [0, {u - 1}].")
    per_agent = pi[st[:, None], np.arange(n)[None, :], ac]
    return per_agent.prod(axis=1)


def _check_for(mmdp: MMDP, policy: ArrayLike) -> NDArray[np.float64]:
    return check_policy(policy, n_states=mmdp.n_states, action_counts=mmdp.action_shape)


@validate_params(mmdp=Instance(MMDP, "an MMDP"), policy=Checked(_POLICY + " for the MMDP"))
def state_transition_matrix(mmdp: MMDP, policy: ArrayLike) -> NDArray[np.float64]:
    """P^pi(s, s') = sum_u pi(u|s) P(s)(u, s'), through rank-1 inner products: (|S|, |S|)."""
    pi = _check_for(mmdp, policy)
    out = np.empty((mmdp.n_states, mmdp.n_states))
    for s in range(mmdp.n_states):
        coef = mmdp.transition_weights[s].copy()
        for i, f in enumerate(mmdp.transition_factors):
            coef *= pi[s, i, : f.shape[1]] @ f[s]
        out[s] = mmdp.next_state_factors[s] @ coef
    return out


@validate_params(mmdp=Instance(MMDP, "an MMDP"), policy=Checked(_POLICY + " for the MMDP"))
def expected_rewards(mmdp: MMDP, policy: ArrayLike) -> NDArray[np.float64]:
    """R^pi(s) = <R(s), (x)_i pi_i(.|s)>: shape (|S|,)."""
    pi = _check_for(mmdp, policy)
    counts = mmdp.action_shape
    return np.array(
        [
            inner_rank1(mmdp.reward(s), [pi[s, i, :c] for i, c in enumerate(counts)])
            for s in range(mmdp.n_states)
        ]
    )


@validate_params(transition_matrix=Checked("a square row-stochastic matrix"))
def stationary_distribution(transition_matrix: ArrayLike) -> NDArray[np.float64]:
    """The stationary distribution rho of a row-stochastic matrix: rho P = rho, sum rho = 1.

    Solved as a least-squares system ``[P^T - I; 1^T] rho = [0; 1]`` (LAPACK), which is exact
    for an ergodic chain (Assumption 3).
    """
    p = as_real(transition_matrix, "transition_matrix", "stationary_distribution")
    if p.ndim != 2 or p.shape[0] != p.shape[1] or p.shape[0] < 1:
        raise ValueError(
            f"The 'transition_matrix' must be square with at least one state. Got shape {p.shape}."
        )
    if not np.all(np.isfinite(p)) or p.min() < -1e-12 or np.abs(p.sum(axis=1) - 1).max() > 1e-9:
        raise ValueError("The 'transition_matrix' must be row-stochastic (rows are distributions).")
    ns = p.shape[0]
    a = np.vstack([p.T - np.eye(ns), np.ones((1, ns))])
    b = np.zeros(ns + 1)
    b[-1] = 1.0
    rho, *_ = np.linalg.lstsq(a, b, rcond=None)
    rho = np.clip(rho, 0.0, None)
    return rho / rho.sum()
