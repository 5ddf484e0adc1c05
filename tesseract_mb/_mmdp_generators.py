"""The generators of `tesseract_mb.mmdp`: random MMDPs of known CP ranks and tensor games.

`generate_mmdp` (the "mixture", "independent" and "shared" transition structures, each built
by its own stacked-array helper) and `tensor_game` (Appendix C.3); `tesseract_mb.mmdp`
re-exports them.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ._mmdp_model import GENERATOR_STRUCTURES, MMDP
from ._validation import MAX_RANK, NONE, SEED, Int, Options, Real, as_generator, validate_params
from .cp import DEFAULT_MAX_DENSE, CPTensor, max_entry
from .exceptions import DenseSizeError

#: Factor entries `generate_mmdp` may create (8 bytes each: 0.75 GiB), checked before any.
MAX_GENERATED_ENTRIES = 10**8


#: Largest number of agents the generators build: every agent is one factor array per tensor,
#: and 10^4 is far beyond any experiment (the paper's have 5 and 6).
MAX_AGENTS = 10**4


# ---------------------------------------------------------------------- generators
def _gate_factors(
    rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
) -> NDArray[np.float64]:
    """Nonnegative per-agent factors with maximum 1 and values in [1 - 1/sqrt(n), 1].

    The range shrinks with n so that a product over n agents stays of order one (its mean is
    about exp(-sqrt(n)/2)) instead of vanishing like 2^-n for uniform [0, 1] factors.
    """
    low = 1.0 - 1.0 / math.sqrt(max(n_agents, 1))
    a = low + (1.0 - low) * rng.random(shape)
    return a / a.max(axis=-2, keepdims=True)


def _edge_gate_counts(n_states: int, k2: int) -> NDArray[np.intp]:
    """Gates m_j per cyclic edge j, as many as 1 + m_t + m_{t-1} <= k2 allows for every t.

    Even edges get ceil((k2 - 1) / 2), odd edges floor((k2 - 1) / 2); with an odd |S| the last
    edge (even, and adjacent to edge 0) gets the floor too. This maximises sum_j m_j: the
    cyclic constraint m_t + m_{t-1} <= k2 - 1 summed over t bounds it by |S| (k2 - 1) / 2,
    and these counts reach floor(|S| (k2 - 1) / 2). |S| = 1 has no edges.
    """
    if n_states == 1:
        return np.zeros(0, dtype=np.intp)
    hi, lo = -(-(k2 - 1) // 2), (k2 - 1) // 2
    counts = np.where(np.arange(n_states) % 2 == 0, hi, lo).astype(np.intp)
    if n_states % 2 == 1:
        counts[-1] = lo
    return counts


def _edge_slice_rank(counts: NDArray[np.intp]) -> int:
    """Components touching the busiest slice t: the constant, edge t and edge t-1 (cyclic)."""
    if counts.size == 0:
        return 1
    return int((1 + counts + np.roll(counts, 1)).max())


def _cyclic_edge_transitions(
    rng: np.random.Generator,
    q0: NDArray[np.float64],
    counts: NDArray[np.intp],
    n_agents: int,
    n_actions: int,
    min_prob: float,
) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """Stacked CP arrays of P(s)(u, .) = q0(s) + sum_j sum_{r < m_j} c_{j,r} g_{j,r}(u) d_j.

    d_j = e_j - e_{(j+1) mod |S|} sums to zero, so every row sums to one exactly. Slice j+1
    loses at most sum_r c_{j,r} (gates lie in [0, 1]), which is a random fraction in [0.5, 1)
    of q0(j+1) - min_prob: every probability stays at least min_prob, and the gates are of
    the same order as that budget.
    """
    ns = q0.shape[0]
    edge_of = np.repeat(np.arange(counts.size), counts)  # the edge of every gate
    n_gates = edge_of.size
    cols = np.arange(n_gates)
    directions = np.zeros((ns, n_gates))
    directions[edge_of, cols] = 1.0
    directions[(edge_of + 1) % ns, cols] = -1.0
    gates = _gate_factors(rng, (n_agents, ns, n_actions, n_gates), n_agents)
    budget = q0[:, (np.arange(counts.size) + 1) % ns] - min_prob  # (S, edges)
    budget *= 0.5 + 0.5 * rng.random(budget.shape)
    c = np.empty((ns, n_gates))
    for j, m_j in enumerate(counts):
        if m_j:
            c[:, edge_of == j] = budget[:, j, None] * rng.dirichlet(np.ones(m_j), size=ns)
    weights = np.concatenate([np.ones((ns, 1)), c], axis=1)
    factors = tuple(
        np.concatenate([np.ones((ns, n_actions, 1)), gates[i]], axis=2) for i in range(n_agents)
    )
    next_state = np.concatenate(
        [q0[:, :, None], np.broadcast_to(directions, (ns, ns, n_gates))], axis=2
    )
    return weights, factors, next_state


def _shared_transitions(
    rng: np.random.Generator,
    q: NDArray[np.float64],
    n_agents: int,
    n_states: int,
    n_actions: int,
) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """Stacked CP arrays of P(s)(u, .) = q_0 + sum_{r >= 1} w_r b_r(s) g_r(u) (q_r - q_0).

    ``q`` (k2, |S'|) holds the next-state distributions q_0..q_{k2-1}, shared by every state,
    as are the gates g_r(u) = prod_i a_{r,i}(u_i) in [0, 1] (maximum 1, `_gate_factors`) and
    the weights w_r (a Dirichlet draw: they sum to one); only the state factors b_r(s) in
    [0, 1] (maximum 1 over the states) differ between states. The gates' total
    sum_r w_r b_r(s) g_r(u) is at most one, so every fibre is a convex combination of the
    q_r, and the action and state effects span their whole range. Stacked over s these are
    the slices of one order-(n+2) CP tensor over (s, u_1..u_n, s') of rank k2: the state
    mode's factor is (1, b_1(s), ..., b_{k2-1}(s)).
    """
    k2 = q.shape[0]
    gates = _gate_factors(rng, (n_agents, n_actions, k2), n_agents)
    gates[:, :, 0] = 1.0  # component 0 is the constant q_0
    mix = np.concatenate([[1.0], rng.dirichlet(np.ones(k2 - 1))]) if k2 > 1 else np.ones(1)
    state_factor = rng.random((n_states, k2))
    state_factor /= state_factor.max(axis=0, keepdims=True)
    state_factor[:, 0] = 1.0
    weights = mix[None, :] * state_factor
    nxt = (q - q[:1]).T  # (S', k2): zero-sum directions q_r - q_0 ...
    nxt[:, 0] = q[0]  # ... and the intercept q_0
    factors = tuple(
        np.array(np.broadcast_to(gates[i], (n_states, n_actions, k2))) for i in range(n_agents)
    )
    return weights, factors, np.array(np.broadcast_to(nxt, (n_states, n_states, k2)))


@validate_params(
    n_agents=Int(1, MAX_AGENTS),
    n_actions=Int(1),
    n_states=Int(1),
    reward_rank=Int(1, MAX_RANK),
    transition_rank=Int(1, MAX_RANK),
    gamma=Real(0.0, 1.0, high_open=True),
    structure=Options(GENERATOR_STRUCTURES),
    min_prob=Real(0.0, 1.0, high_open=True),  # and below 1 / n_states, checked in the body
    rng=SEED,
)
def generate_mmdp(
    n_agents: int,
    n_actions: int,
    n_states: int,
    *,
    reward_rank: int = 2,
    transition_rank: int = 2,
    gamma: float = 0.9,
    structure: str = "mixture",
    min_prob: float = 1e-3,
    rng: int | np.random.Generator | None = None,
) -> MMDP:
    """Generate a random MMDP with known CP ranks (DESIGN.md, "Generator").

    Parameters
    ----------
    n_agents, n_actions, n_states : int >= 1
        n, |U| and |S|.
    reward_rank : int >= 1, default 2
        k1: R(s) = sum_{r <= k1} w_r (x)_i a_{r,i} with nonnegative factors of maximum 1 and
        weights summing to one, so every reward lies in [0, 1] without densifying.
    transition_rank : int >= 1, default 2
        k2, the rank bound of every slice P(s, s') (Assumption 2). The MMDP declares the
        largest slice rank the construction produces, which is k2 except for the
        ``"independent"`` structure with |S| = 1 (then 1).
    gamma : float in [0, 1), default 0.9
    structure : {"mixture", "independent", "shared"}, default "mixture"
        ``"mixture"``: P(s)(u, .) = q_0 + sum_{r=1}^{k2-1} g_r(u) (q_r - q_0) with rank-1 gates
        g_r(u) = w_r prod_i a_{r,i}(u_i) >= 0 and sum_r g_r(u) <= 1: an order-(n+1) CP
        tensor of rank k2 (k2 intrinsic factors of the joint action move the state).
        ``"independent"`` (cyclic edges): P(s)(u, .) = q_0 + sum_j sum_{r < m_j} c_{j,r}
        g_{j,r}(u) d_j with a full-support q_0, zero-sum directions
        d_j = e_j - e_{(j+1) mod |S|} for the |S| edges j of a cycle over the next states,
        rank-1 gates g_{j,r}(u) = prod_i a_{j,r,i}(u_i) in [0, 1] and weights c_{j,r} >= 0
        summing over r to a random fraction in [0.5, 1) of q_0(j+1) - min_prob. Slice t is
        touched by the constant, edge t and edge t-1, so it has at most 1 + m_t + m_{t-1}
        components; m_j alternates ceil((k2-1)/2), floor((k2-1)/2) around the cycle (floor
        on the last edge when |S| is odd) so that every slice stays within k2. Neighbouring
        slices share one edge's gates, but no gate touches more than two slices, and P(s) as
        an order-(n+1) tensor has 1 + sum_j m_j components
        (1 + |S| for k2 = 3), so the rank of Q^pi(s) can reach k1 + 1 + sum_j m_j, above
        k1 + k2 for |S| >= 3 and k2 >= 3, or |S| >= 4 and k2 = 2 (Theorem 1's |S| factor;
        the gates are nearly parallel, so the extra singular values are small). The declared
        transition_rank is the largest slice count produced: k2 for |S| >= 2, and 1 for
        |S| = 1 (no edges: P(s) is the constant q_0).
        ``"shared"``: the states share their factors, P(s)(u, .) = q_0 + sum_{r=1}^{k2-1}
        w_r b_r(s) g_r(u) (q_r - q_0) with the distributions q_r, gates
        g_r(u) = prod_i a_{r,i}(u_i) in [0, 1] and weights w_r (summing to one) common to
        all states, and state factors b_r(s) in [0, 1]. Stacked over s, the P(s)
        are the slices of ONE order-(n+2) CP tensor over (s, u_1..u_n, s') of rank k2 (state
        factor (1, b_1(s), ..., b_{k2-1}(s))), so the mode-s unfolding of the stacked
        transitions has rank <= k2 while |S| per-state fits see |S| separate problems. Every
        P(s) is stored as that slice, an exact CP tensor with k2 components, and every fibre
        is a convex combination of the q_r: a distribution, with each P(s) of rank <= k2 and
        each slice P(s, s') of rank <= k2 (Assumption 2 with the requested k2).
    min_prob : float in [0, 1/|S|), default 1e-3
        Every next-state probability is at least this (Assumption 3: the chain is ergodic).
    rng : int, Generator or None
        Seed; the same seed gives the same MMDP.

    Returns
    -------
    MMDP

    Examples
    --------
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> m.n_agents, m.n_actions, m.n_states, m.reward_rank, m.transition_rank
    (3, 4, 2, 2, 2)
    >>> e = generate_mmdp(4, 3, 4, transition_rank=3, structure="independent", rng=0)
    >>> e.transition_rank, e.transition_weights.shape[1]  # one gate per edge: 1 + |S|
    (3, 5)
    >>> sh = generate_mmdp(3, 4, 5, transition_rank=3, structure="shared", rng=0)
    >>> bool(np.all(sh.next_state_factors == sh.next_state_factors[0]))  # shared by all states
    True
    """
    f = "generate_mmdp"
    n, u, ns, k1, k2 = n_agents, n_actions, n_states, reward_rank, transition_rank
    if min_prob * ns >= 1:
        raise ValueError(
            f"{f}: 'n_states' times 'min_prob' must be below 1 (every next-state probability "
            f"is at least min_prob); got n_states={ns} and min_prob={min_prob:g}. Use fewer "
            f"states or a smaller min_prob (below {1.0 / ns:.3g})."
        )
    entries = ns * n * u * (k1 + k2) + ns * k2 * ns  # factor entries of R and P, all states
    if entries > MAX_GENERATED_ENTRIES:
        raise ValueError(
            f"{f}: n_agents={n}, n_actions={u}, n_states={ns}, reward_rank={k1} and "
            f"transition_rank={k2} make {entries:.3g} factor entries ({entries * 8 / 2**30:.3g} "
            f"GiB); at most {MAX_GENERATED_ENTRIES:.0e} are generated."
        )
    gen = as_generator(rng)
    r_stream, p_stream = gen.spawn(2)

    reward_weights = r_stream.dirichlet(np.ones(k1), size=ns)
    reward_factors = tuple(_gate_factors(r_stream, (ns, u, k1), n) for _ in range(n))

    def distributions(size: tuple[int, ...]) -> NDArray[np.float64]:
        q = p_stream.dirichlet(np.ones(ns), size=size)
        return min_prob + (1.0 - ns * min_prob) * q

    if structure == "mixture":
        t_weights, t_factors, next_state = _mixture_transitions(
            p_stream, distributions((ns, k2)), n, ns, u, k2
        )
    elif structure == "shared":
        t_weights, t_factors, next_state = _shared_transitions(
            p_stream, distributions((k2,)), n, ns, u
        )
    else:
        counts = _edge_gate_counts(ns, k2)
        t_weights, t_factors, next_state = _cyclic_edge_transitions(
            p_stream, distributions((ns,)), counts, n, u, min_prob
        )
        k2 = _edge_slice_rank(counts)  # declared honestly: at most the requested k2
    return MMDP(
        reward_weights=reward_weights,
        reward_factors=reward_factors,
        transition_weights=t_weights,
        transition_factors=t_factors,
        next_state_factors=next_state,
        gamma=gamma,
        reward_rank=k1,
        transition_rank=k2,
        structure=structure,
    )


def _mixture_transitions(
    rng: np.random.Generator, q: NDArray[np.float64], n: int, ns: int, u: int, k2: int
) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """The "mixture" structure: P(s)(u, .) = q_0 + sum_{r >= 1} w_r g_r(u) (q_r - q_0), from
    the component distributions ``q`` (S, k2, S'); weights, gate factors, next-state factors."""
    gates = _gate_factors(rng, (n, ns, u, k2), n)
    gates[:, :, :, 0] = 1.0  # component 0 is the constant q_0
    # Weights of the gates r >= 1 sum to less than one, so sum_r g_r(u) < 1 for every u.
    mix = rng.dirichlet(np.ones(k2), size=ns)
    t_weights = mix.copy()
    t_weights[:, 0] = 1.0
    nxt = q - q[:, :1, :]
    nxt[:, 0, :] = q[:, 0, :]
    next_state = np.transpose(nxt, (0, 2, 1))  # (S, S', k2)
    return t_weights, tuple(gates[i] for i in range(n)), next_state


@validate_params(
    n_agents=Int(1, MAX_AGENTS),
    n_actions=Int(1),
    rank=Int(1, MAX_RANK),
    rng=SEED,
    max_entries=(Int(1), NONE),
)
def tensor_game(
    n_agents: int,
    n_actions: int,
    rank: int,
    *,
    rng: int | np.random.Generator | None = None,
    max_entries: int | None = 10**8,
) -> MMDP:
    """The stateless tensor game of Appendix C.3: |S| = 1, gamma = 0.

    The reward is T = sum_{r <= rank} (x)_i u_{i,r} with u_{i,r} drawn from |N(0, 1)|^|U|,
    normalised so that its maximum entry is exactly 1. Finding that maximum needs an
    exhaustive search, so the joint action space is limited to ``max_entries`` entries.

    Examples
    --------
    >>> g = tensor_game(3, 4, 2, rng=0)
    >>> g.n_states, g.gamma
    (1, 0.0)
    """
    f = "tensor_game"
    n, u, k = n_agents, n_actions, rank
    # Sizes before any allocation: the exhaustive search's entries (exactly in max_entry,
    # once the factors are known to be small), and the factors.
    limit = DEFAULT_MAX_DENSE if max_entries is None else max_entries
    if u > 1 and n * math.log2(u) > math.log2(limit) + 1:
        raise DenseSizeError(
            f"{f}: n_actions={u} and n_agents={n} make {u}^{n} joint actions; finding the "
            f"maximum searches them all, at most max_entries={limit:.3g}."
        )
    if n * u * k > MAX_GENERATED_ENTRIES:
        raise ValueError(
            f"{f}: n_agents={n}, n_actions={u} and rank={k} make {n * u * k:.3g} factor "
            f"entries; at most {MAX_GENERATED_ENTRIES:.0e} are generated."
        )
    gen = as_generator(rng)
    factors = [np.abs(gen.standard_normal((u, k))) for _ in range(n)]
    best, _ = max_entry(CPTensor((np.ones(k), factors)), max_entries=max_entries)
    weights = np.full(k, 1.0 / best)
    return MMDP(
        reward_weights=weights[None, :],
        reward_factors=tuple(fct[None] for fct in factors),
        transition_weights=np.ones((1, 1)),
        transition_factors=tuple(np.ones((1, u, 1)) for _ in range(n)),
        next_state_factors=np.ones((1, 1, 1)),
        gamma=0.0,
        reward_rank=k,
        transition_rank=1,
        structure="game",
    )
