"""Tests of ``tesseract_mb.mmdp``: generators, invariants, declared ranks, files, bad input.

Tolerances used throughout (stated once, referenced in every failure message):

- ``PROB_TOL = 1e-12``: probabilities sum to one, lie above ``min_prob`` and rewards below 1
  up to this absolute error (float64 sums of a handful of O(1) terms are exact to ~1e-16).
- ``RANK_RTOL = 1e-9``: a singular value counts towards the numerical rank of an unfolding when
  it exceeds ``RANK_RTOL`` times the largest absolute entry of the matrix (the largest singular
  value is within a factor sqrt(M N) of it). Rank violations by a broken generator come
  from whole extra components, whose singular values are O(1), far above this threshold.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tensorly.base import unfold

from tesseract_mb.cp import CPTensor, DenseSizeError, distance, to_dense
from tesseract_mb.mmdp import (
    GENERATOR_STRUCTURES,
    MMDP,
    MMDP_FORMAT,
    MMDP_FORMAT_VERSION,
    MMDP_RAGGED_FORMAT_VERSION,
    STRUCTURES,
    generate_mmdp,
    load_mmdp,
    save_mmdp,
    tensor_game,
)
from tesseract_mb.planning import evaluate_policy
from tesseract_mb.policies import random_policy

PROB_TOL = 1e-12
RANK_RTOL = 1e-9
#: Numerical rank of Q^pi unfoldings: singular values above this times the largest one.
Q_RANK_RTOL = 1e-9
DEFAULT_MIN_PROB = 1e-3
#: tensor_game normalises by the exhaustive maximum: the dense maximum is 1 to a few ulps.
GAME_MAX_TOL = 4 * np.finfo(float).eps

ARRAY_FIELDS = ("reward_weights", "transition_weights", "next_state_factors")
FACTOR_FIELDS = ("reward_factors", "transition_factors")
SCALAR_FIELDS = ("gamma", "reward_rank", "transition_rank", "structure")


# ---------------------------------------------------------------------------- helpers
def dense_from_factors(
    weights: np.ndarray, factors: list[np.ndarray] | tuple[np.ndarray, ...]
) -> np.ndarray:
    """Reference dense CP tensor by explicit outer products (independent of tensorly)."""
    k = weights.shape[0]
    out = np.asarray(weights, dtype=float)[None, :]
    for f in factors:
        out = (out[:, None, :] * f[None, :, :]).reshape(-1, k)
    return out.sum(axis=1).reshape(tuple(f.shape[0] for f in factors))


def all_joint_actions(n_agents: int, n_actions: int) -> np.ndarray:
    """Every joint action, in C order of the dense tensor: shape (|U|^n, n)."""
    shape = (n_actions,) * n_agents
    return np.stack(np.unravel_index(np.arange(n_actions**n_agents), shape), axis=1)


def numerical_ranks(mats: np.ndarray) -> np.ndarray:
    """``np.linalg.matrix_rank`` of a stack ``(..., M, N)`` of matrices.

    Tolerance: ``RANK_RTOL`` times the largest absolute entry of each matrix (a zero matrix has
    rank 0).
    """
    scale = np.abs(mats).max(axis=(-2, -1))
    return np.asarray(np.linalg.matrix_rank(mats, tol=RANK_RTOL * scale))


def numerical_rank(mat: np.ndarray) -> int:
    return int(numerical_ranks(mat[None])[0])


def unfoldings(tensor: np.ndarray) -> dict[str, np.ndarray]:
    """Every mode-m unfolding (``tensorly.base.unfold``) plus the most square reshape."""
    mats = {f"mode-{m} unfolding": unfold(tensor, m) for m in range(tensor.ndim)}
    h = math.ceil(tensor.ndim / 2)
    mats[f"square unfolding (modes <{h} vs rest)"] = tensor.reshape(math.prod(tensor.shape[:h]), -1)
    return mats


def batched_unfoldings(stack: np.ndarray) -> dict[str, np.ndarray]:
    """:func:`unfoldings` of every ``stack[b]`` at once: name -> array (B, M, N)."""
    b, shape = stack.shape[0], stack.shape[1:]
    mats = {
        f"mode-{m} unfolding": np.moveaxis(stack, m + 1, 1).reshape(b, shape[m], -1)
        for m in range(len(shape))
    }
    h = math.ceil(len(shape) / 2)
    mats[f"square unfolding (modes <{h} vs rest)"] = stack.reshape(b, math.prod(shape[:h]), -1)
    return mats


def mmdp_arrays(m: MMDP) -> dict[str, np.ndarray]:
    out = {name: getattr(m, name) for name in ARRAY_FIELDS}
    for name in FACTOR_FIELDS:
        for i, f in enumerate(getattr(m, name)):
            out[f"{name}[{i}]"] = f
    return out


def assert_same_mmdp(a: MMDP, b: MMDP, what: str) -> None:
    arr_a, arr_b = mmdp_arrays(a), mmdp_arrays(b)
    assert arr_a.keys() == arr_b.keys(), f"{what}: different factor counts"
    for name in arr_a:
        np.testing.assert_array_equal(arr_a[name], arr_b[name], err_msg=f"{what}: {name} differ")
        assert arr_a[name].dtype == arr_b[name].dtype, f"{what}: {name} dtype differs"
    for name in SCALAR_FIELDS:
        assert getattr(a, name) == getattr(b, name), f"{what}: field {name} differs"
        assert type(getattr(a, name)) is type(getattr(b, name)), f"{what}: {name} type differs"


def mmdp_kwargs(m: MMDP) -> dict[str, Any]:
    """Writable copies of every constructor argument of ``m``."""
    kw: dict[str, Any] = {name: np.array(getattr(m, name)) for name in ARRAY_FIELDS}
    for name in FACTOR_FIELDS:
        kw[name] = tuple(np.array(f) for f in getattr(m, name))
    for name in SCALAR_FIELDS:
        kw[name] = getattr(m, name)
    return kw


def dense_model(m: MMDP) -> tuple[np.ndarray, np.ndarray]:
    """R stacked over states (|S|, |U|.., ) and P stacked (|S|, |U|.., |S|), by ``to_dense``."""
    r = np.stack([to_dense(m.reward(s)) for s in range(m.n_states)])
    p = np.stack([to_dense(m.transition(s)) for s in range(m.n_states)])
    return r, p


def check_dense_invariants(
    m: MMDP, min_prob: float, label: str, dense: tuple[np.ndarray, np.ndarray] | None = None
) -> None:
    """P >= min_prob >= 0, every P(s)(u, .) sums to one and R in [0, 1], for ALL joint actions."""
    r, p = dense_model(m) if dense is None else dense
    assert r.shape == (m.n_states, *m.action_shape), f"{label}: R shape {r.shape}"
    assert p.shape == (m.n_states, *m.action_shape, m.n_states), f"{label}: P shape {p.shape}"
    s_r = np.unravel_index(np.argmin(r), r.shape)[0]
    assert r.min() >= 0.0, f"{label}: R(s={s_r}) has negative entry {r.min():.3g}"
    s_r = np.unravel_index(np.argmax(r), r.shape)[0]
    assert r.max() <= 1.0 + PROB_TOL, f"{label}: R(s={s_r}) max {r.max():.17g} > 1 + {PROB_TOL}"
    s_p = np.unravel_index(np.argmin(p), p.shape)[0]
    assert p.min() >= -PROB_TOL, f"{label}: P(s={s_p}) has negative entry {p.min():.3g}"
    assert p.min() >= min_prob - PROB_TOL, (
        f"{label}: P(s={s_p}) min {p.min():.6g} < min_prob={min_prob} (tol {PROB_TOL})"
    )
    dev = np.abs(p.sum(axis=-1) - 1.0)
    s_d = np.unravel_index(np.argmax(dev), dev.shape)[0]
    assert dev.max() <= PROB_TOL, (
        f"{label}: sum_s' P(s={s_d})(u, s') is off one by {dev.max():.3g} (tol {PROB_TOL})"
    )


def check_rank_bounds(
    m: MMDP, label: str, dense: tuple[np.ndarray, np.ndarray] | None = None
) -> None:
    """Unfolding ranks of R(s), P(s, s') and P(s) never exceed the declared / stored ranks."""
    r, p = dense_model(m) if dense is None else dense
    ns = m.n_states
    n_components = m.transition_weights.shape[1]
    for how, mats in batched_unfoldings(r).items():
        ranks = numerical_ranks(mats)
        assert ranks.max() <= m.reward_rank, (
            f"{label}: rank of the {how} of R(s={int(np.argmax(ranks))}) is {ranks.max()} > "
            f"reward_rank={m.reward_rank} (RANK_RTOL={RANK_RTOL})"
        )
    for how, mats in batched_unfoldings(p).items():
        ranks = numerical_ranks(mats)
        assert ranks.max() <= n_components, (
            f"{label}: rank of the {how} of P(s={int(np.argmax(ranks))}) is {ranks.max()} > "
            f"{n_components} stored components (RANK_RTOL={RANK_RTOL})"
        )
    slices = np.stack(
        [
            dense_from_factors(*m.transition_slice(s, s_next))
            for s in range(ns)
            for s_next in range(ns)
        ]
    )
    np.testing.assert_allclose(
        slices,
        np.moveaxis(p, -1, 1).reshape(slices.shape),
        rtol=0,
        atol=1e-14,
        err_msg=f"{label}: transition_slice(s, s') differs from P(s)[..., s']",
    )
    for how, mats in batched_unfoldings(slices).items():
        ranks = numerical_ranks(mats)
        s, s_next = divmod(int(np.argmax(ranks)), ns)
        assert ranks.max() <= m.transition_rank, (
            f"{label}: rank of the {how} of P(s={s}, s'={s_next}) is {ranks.max()} > "
            f"transition_rank={m.transition_rank} (RANK_RTOL={RANK_RTOL})"
        )


def reference_gate_counts(n_states: int, k2: int) -> list[int]:
    """The "independent" structure's gates per cyclic edge, spelled out edge by edge.

    Even edges ceil((k2 - 1) / 2), odd edges floor((k2 - 1) / 2), and the floor on the last
    edge when |S| is odd (it is even and adjacent to edge 0). |S| = 1 has no edges.
    """
    if n_states == 1:
        return []
    hi, lo = math.ceil((k2 - 1) / 2), (k2 - 1) // 2
    counts = [hi if j % 2 == 0 else lo for j in range(n_states)]
    if n_states % 2 == 1:
        counts[-1] = lo
    return counts


def reference_slice_counts(n_states: int, k2: int) -> np.ndarray:
    """Components touching P(s, t): the constant, edge t (+) and edge t-1 (-), every s."""
    m = reference_gate_counts(n_states, k2)
    if not m:
        return np.ones((1, 1), dtype=int)
    per_slice = [1 + m[t] + m[(t - 1) % n_states] for t in range(n_states)]
    return np.tile(per_slice, (n_states, 1))


def expected_components(structure: str, k2: int, n_states: int) -> int:
    return k2 if structure == "mixture" else 1 + sum(reference_gate_counts(n_states, k2))


def expected_transition_rank(structure: str, k2: int, n_states: int) -> int:
    """The declared k2: as requested, except the edge-free "independent" |S| = 1 (rank 1)."""
    if structure == "mixture":
        return k2
    return int(reference_slice_counts(n_states, k2).max())


# ---------------------------------------------------------------------------- small grid
SMALL_GRID = [
    pytest.param(structure, n, u, ns, id=f"{structure}-n{n}-U{u}-S{ns}")
    for structure in STRUCTURES
    for n in range(1, 5)
    for u in range(2, 6)
    for ns in range(1, 5)
]
RANK_PAIRS = list(itertools.product(range(1, 4), range(1, 4)))
GRID_SEEDS = (0, 12345)


@pytest.mark.parametrize(("structure", "n_agents", "n_actions", "n_states"), SMALL_GRID)
def test_generate_mmdp_invariants_and_rank_bounds_on_small_grid(
    structure: str, n_agents: int, n_actions: int, n_states: int
) -> None:
    for (k1, k2), seed in itertools.product(RANK_PAIRS, GRID_SEEDS):
        label = f"{structure} n={n_agents} U={n_actions} S={n_states} k1={k1} k2={k2} seed={seed}"
        m = generate_mmdp(
            n_agents,
            n_actions,
            n_states,
            reward_rank=k1,
            transition_rank=k2,
            structure=structure,
            rng=seed,
        )
        assert (m.n_agents, m.n_actions, m.n_states) == (n_agents, n_actions, n_states), label
        declared = expected_transition_rank(structure, k2, n_states)
        assert (m.reward_rank, m.transition_rank) == (k1, declared), label
        assert declared == (1 if structure == "independent" and n_states == 1 else k2), label
        if structure == "independent":  # declared exactly (mixture with |S| = 1 over-declares)
            np.testing.assert_array_equal(
                m.slice_component_counts(),
                reference_slice_counts(n_states, k2),
                err_msg=f"{label}: components touching each slice P(s, s')",
            )
        assert m.structure == structure, label
        assert m.reward_weights.shape == (n_states, k1), label
        assert m.transition_weights.shape[1] == expected_components(structure, k2, n_states), (
            f"{label}: {m.transition_weights.shape[1]} stored transition components"
        )
        dense = dense_model(m)
        check_dense_invariants(m, DEFAULT_MIN_PROB, label, dense)
        check_rank_bounds(m, label, dense)


@settings(max_examples=80, deadline=None)
@given(
    structure=st.sampled_from(GENERATOR_STRUCTURES),
    n_agents=st.integers(1, 4),
    n_actions=st.integers(2, 5),
    n_states=st.integers(1, 4),
    k1=st.integers(1, 4),
    k2=st.integers(1, 4),
    min_prob_frac=st.floats(0.0, 0.99),
    gamma=st.floats(0.0, 0.999),
    seed=st.integers(0, 2**32 - 1),
)
def test_generate_mmdp_invariants_hypothesis(
    structure: str,
    n_agents: int,
    n_actions: int,
    n_states: int,
    k1: int,
    k2: int,
    min_prob_frac: float,
    gamma: float,
    seed: int,
) -> None:
    min_prob = min_prob_frac / n_states
    label = (
        f"{structure} n={n_agents} U={n_actions} S={n_states} k1={k1} k2={k2} "
        f"min_prob={min_prob!r} seed={seed}"
    )
    m = generate_mmdp(
        n_agents,
        n_actions,
        n_states,
        reward_rank=k1,
        transition_rank=k2,
        gamma=gamma,
        structure=structure,
        min_prob=min_prob,
        rng=seed,
    )
    assert m.gamma == gamma, label
    dense = dense_model(m)
    check_dense_invariants(m, min_prob, label, dense)
    check_rank_bounds(m, label, dense)


@pytest.mark.parametrize("structure", GENERATOR_STRUCTURES)
@pytest.mark.parametrize("seed", [0, 2021])
def test_large_instance_invariants_without_densifying(structure: str, seed: int) -> None:
    n, u, ns, k1, k2 = 10, 10, 4, 3, 3
    m = generate_mmdp(n, u, ns, reward_rank=k1, transition_rank=k2, structure=structure, rng=seed)
    assert m.n_joint_actions == 10**10
    with pytest.raises(DenseSizeError, match="entries"):
        to_dense(m.reward(0))  # the guard that keeps this test honest: no dense path exists
    rng = np.random.default_rng(seed + 1)
    n_samples = 5000
    states = rng.integers(0, ns, size=n_samples)
    actions = rng.integers(0, u, size=(n_samples, n))
    probs = m.next_state_probs(states, actions)
    rewards = m.reward_at(states, actions)
    assert probs.shape == (n_samples, ns)
    assert rewards.shape == (n_samples,)
    assert probs.min() >= -PROB_TOL, f"negative next-state probability {probs.min():.3g}"
    assert probs.min() >= DEFAULT_MIN_PROB - PROB_TOL, (
        f"next-state probability {probs.min():.6g} below min_prob={DEFAULT_MIN_PROB}"
    )
    dev = np.abs(probs.sum(axis=1) - 1.0).max()
    assert dev <= PROB_TOL, f"next-state distributions are off one by {dev:.3g}"
    assert rewards.min() >= 0.0, f"negative reward {rewards.min():.3g}"
    assert rewards.max() <= 1.0 + PROB_TOL, f"reward {rewards.max():.17g} > 1"
    # The distributions must really depend on the joint action (not a constant chain).
    for s in range(ns):
        spread = np.ptp(probs[states == s], axis=0).max()
        assert spread > 1e-6, f"P(s={s})(u, .) does not vary with u (spread {spread:.3g})"

    # Element-wise reference for a few samples, by loops over the stored components.
    for j in range(20):
        s, a = int(states[j]), actions[j]
        ref_r = sum(
            m.reward_weights[s, c] * math.prod(m.reward_factors[i][s, a[i], c] for i in range(n))
            for c in range(m.reward_weights.shape[1])
        )
        ref_p = [
            sum(
                m.transition_weights[s, c]
                * math.prod(m.transition_factors[i][s, a[i], c] for i in range(n))
                * m.next_state_factors[s, s2, c]
                for c in range(m.transition_weights.shape[1])
            )
            for s2 in range(ns)
        ]
        assert rewards[j] == pytest.approx(ref_r, abs=1e-13), f"reward_at sample {j}"
        np.testing.assert_allclose(probs[j], ref_p, atol=1e-13, err_msg=f"sample {j}")

    # Certificates over ALL 10^10 joint actions, in CP form.
    for s in range(ns):
        # Rewards: nonnegative factors with column maximum <= 1 and weights summing to <= 1
        # bound every entry by sum_r w_r prod_i max_u a_{r,i}(u) <= 1.
        facs = [f[s] for f in m.reward_factors]
        assert min(f.min() for f in facs) >= 0.0, f"negative reward factor in s={s}"
        assert m.reward_weights[s].min() >= 0.0, f"negative reward weight in s={s}"
        bound = float(np.sum(m.reward_weights[s] * np.prod([f.max(axis=0) for f in facs], 0)))
        assert bound <= 1.0 + PROB_TOL, f"R(s={s}) upper bound {bound:.17g} > 1"
        # Normalisation: sum_{s'} P(s)(u, s') as an order-n CP tensor equals all-ones; the RMS
        # deviation over the 10^10 entries, computed through Gram matrices, is tiny.
        marg = CPTensor(
            (
                m.transition_weights[s] * m.next_state_factors[s].sum(axis=0),
                [f[s] for f in m.transition_factors],
            )
        )
        ones = CPTensor((np.ones(1), [np.ones((u, 1)) for _ in range(n)]))
        rms = distance(marg, ones) / math.sqrt(m.n_joint_actions)
        assert rms <= 1e-6, f"RMS deviation of sum_s' P(s={s}) from one is {rms:.3g}"


def test_batched_unfoldings_match_tensorly_unfold() -> None:
    stack = np.random.default_rng(0).random((3, 2, 3, 4, 5))
    batched = batched_unfoldings(stack)
    for b in range(3):
        single = unfoldings(stack[b])
        assert single.keys() == batched.keys()
        for how, mat in single.items():
            np.testing.assert_array_equal(batched[how][b], mat, err_msg=how)
    low_rank = np.einsum("ir,jr->ij", *np.random.default_rng(1).random((2, 6, 2)))
    assert numerical_rank(low_rank) == 2
    assert numerical_rank(np.zeros((3, 3))) == 0


# ---------------------------------------------------------------------------- ranks: |S| factor
@pytest.mark.parametrize(
    ("n_agents", "n_actions", "n_states", "k2", "seed"),
    [(2, 4, 4, 3, 0), (3, 3, 3, 3, 1), (2, 5, 4, 2, 7), (1, 4, 5, 3, 3), (2, 3, 5, 4, 4)],
)
def test_independent_structure_p_of_s_rank_exceeds_transition_rank(
    n_agents: int, n_actions: int, n_states: int, k2: int, seed: int
) -> None:
    """The |S| factor of Theorem 1 is real: P(s) has rank above k2 though every slice has <= k2."""
    m = generate_mmdp(
        n_agents, n_actions, n_states, transition_rank=k2, structure="independent", rng=seed
    )
    assert m.transition_rank == k2
    n_components = expected_components("independent", k2, n_states)
    assert m.transition_weights.shape[1] == n_components
    for s in range(n_states):
        p = to_dense(m.transition(s))
        ranks = {how: numerical_rank(mat) for how, mat in unfoldings(p).items()}
        assert max(ranks.values()) <= n_components, f"P(s={s}) ranks {ranks} > {n_components}"
        assert max(ranks.values()) > k2, (
            f"independent, seed={seed}: every unfolding of P(s={s}) has rank <= "
            f"transition_rank={k2} ({ranks}); the |S| factor is not exercised"
        )
        for s_next in range(n_states):
            sl = to_dense(m.transition_slice(s, s_next))
            assert max(numerical_rank(x) for x in unfoldings(sl).values()) <= k2


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_independent_structure_q_pi_rank_exceeds_k1_plus_k2(seed: int) -> None:
    """Q^pi(s) = R(s) + gamma sum_s' V(s') P(s, s') really has rank above k1 + k2.

    n = 4, |U| = 3, |S| = 4, k1 = 1, k2 = 3: one gate per edge, so P(s) has 1 + |S| = 5
    components and Q^pi(s) (the reward, the constant and the four gates weighted by
    V(j) - V(j+1)) can have k1 + 5 = 6 > k1 + k2 = 4; Theorem 1's bound k1 + k2 |S| is 13.
    Rank tolerance: singular values of the 9 x 9 square unfolding above Q_RANK_RTOL = 1e-9
    times the largest. The gates are close to parallel (factors in [1/2, 1]), so the sixth
    singular value is small: measured over these seeds and states, the smallest one kept is
    1.7e-8 of the largest and the largest one dropped 7e-17 (over 60 seeds, 3 of 240 states
    fall to rank 5, none to 4).
    """
    n, u, ns, k1, k2 = 4, 3, 4, 1, 3
    m = generate_mmdp(
        n, u, ns, reward_rank=k1, transition_rank=k2, structure="independent", rng=seed
    )
    assert (m.reward_rank, m.transition_rank) == (k1, k2)
    ev = evaluate_policy(m, random_policy(ns, n, u, rng=1000 + seed))
    for s in range(ns):
        q = to_dense(ev.q[s])
        sv = np.linalg.svd(q.reshape(u**2, u**2), compute_uv=False)
        rank = int(np.count_nonzero(sv > Q_RANK_RTOL * sv[0]))
        assert rank == k1 + 1 + ns, (
            f"seed={seed}: Q^pi(s={s}) square unfolding has rank {rank}, expected "
            f"k1 + 1 + |S| = {k1 + 1 + ns} > k1 + k2 = {k1 + k2} (singular values / largest: "
            f"{np.array2string(sv / sv[0], precision=2)}, tolerance {Q_RANK_RTOL})"
        )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mixture_structure_p_of_s_rank_stays_at_transition_rank(seed: int) -> None:
    """Contrast: in the mixture structure P(s) itself has rank k2, whatever |S|."""
    k2 = 2
    m = generate_mmdp(2, 4, 4, transition_rank=k2, structure="mixture", rng=seed)
    for s in range(m.n_states):
        p = to_dense(m.transition(s))
        ranks = {how: numerical_rank(mat) for how, mat in unfoldings(p).items()}
        assert max(ranks.values()) == k2, f"mixture P(s={s}) unfolding ranks {ranks}, k2={k2}"


def test_reward_rank_is_attained_generically() -> None:
    """The bound is not vacuous: the square unfolding of R(s) reaches k1 for generic factors."""
    for k1 in (1, 2, 3):
        m = generate_mmdp(4, 4, 2, reward_rank=k1, rng=5)
        for s in range(m.n_states):
            mat = unfoldings(to_dense(m.reward(s)))["square unfolding (modes <2 vs rest)"]
            assert numerical_rank(mat) == k1, f"k1={k1}, s={s}"


# ---------------------------------------------------------------------------- shared structure
def joint_transition_cp(m: MMDP) -> CPTensor:
    """The "shared" structure's one CP tensor over (s, u_1..u_n, s'), from the stored arrays:
    the per-state weights are the state factor, the (shared) state-0 factors the rest."""
    return CPTensor(
        (
            np.ones(m.transition_weights.shape[1]),
            [
                m.transition_weights,
                *(f[0] for f in m.transition_factors),
                m.next_state_factors[0],
            ],
        )
    )


SHARED_GRID = [
    pytest.param(n, u, ns, k2, id=f"n{n}-U{u}-S{ns}-k{k2}")
    for n, u, ns, k2 in [
        (1, 3, 1, 1),
        (1, 4, 5, 3),
        (2, 2, 3, 2),
        (2, 4, 6, 4),
        (3, 3, 4, 3),
        (3, 5, 7, 5),
        (4, 2, 2, 4),
    ]
]


@pytest.mark.parametrize(("n_agents", "n_actions", "n_states", "k2"), SHARED_GRID)
@pytest.mark.parametrize("seed", [0, 7])
def test_shared_structure_is_a_valid_mmdp_whose_states_share_factors(
    n_agents: int, n_actions: int, n_states: int, k2: int, seed: int
) -> None:
    label = f"shared n={n_agents} U={n_actions} S={n_states} k2={k2} seed={seed}"
    m = generate_mmdp(
        n_agents, n_actions, n_states, transition_rank=k2, structure="shared", rng=seed
    )
    assert (m.structure, m.transition_rank) == ("shared", k2), label
    assert m.transition_weights.shape == (n_states, k2), label
    # The constructor's own checks (distributions, ranks, shapes) pass on a rebuilt copy.
    assert_same_mmdp(MMDP(**mmdp_kwargs(m)), m, f"{label}: rebuilt through the constructor")
    dense = dense_model(m)
    check_dense_invariants(m, DEFAULT_MIN_PROB, label, dense)
    check_rank_bounds(m, label, dense)
    assert m.slice_component_counts().max() <= k2, f"{label}: a slice P(s, s') exceeds k2"
    # Shared: every state has the same action and next-state factors ...
    for s in range(n_states):
        for i, f in enumerate(m.transition_factors):
            np.testing.assert_array_equal(f[s], f[0], err_msg=f"{label}: agent {i}, state {s}")
        np.testing.assert_array_equal(
            m.next_state_factors[s], m.next_state_factors[0], err_msg=f"{label}: s'-factor {s}"
        )
    # ... so the stacked P(s) are the slices of one rank-k2 CP tensor over (s, u, s').
    joint = joint_transition_cp(m)
    np.testing.assert_allclose(
        to_dense(joint), dense[1], rtol=0, atol=1e-14, err_msg=f"{label}: joint CP != P(s)"
    )
    for how, mat in unfoldings(dense[1]).items():
        assert numerical_rank(mat) <= k2, f"{label}: {how} of the stacked P has rank > {k2}"
    # Nonnegative gates with total weight <= 1 certify the distributions without densifying.
    assert min(f.min() for f in m.transition_factors) >= 0.0, label
    gates = m.transition_weights[:, 1:] * np.prod(
        [f[:, :, 1:].max(axis=1) for f in m.transition_factors], axis=0
    )
    assert gates.min(initial=0.0) >= 0.0, label
    assert gates.sum(axis=1).max() <= 1.0 + PROB_TOL, f"{label}: gates sum above one"


def test_shared_structure_differs_from_mixture_in_the_state_mode() -> None:
    """Contrast: per-state mixtures stacked over s have state-mode rank |S|, shared ones k2."""
    n, u, ns, k2 = 2, 4, 8, 3
    for structure, expected in (("shared", k2), ("mixture", ns)):
        m = generate_mmdp(n, u, ns, transition_rank=k2, structure=structure, rng=3)
        p = dense_model(m)[1]
        rank = numerical_rank(unfold(p, 0))
        assert rank == expected, f"{structure}: mode-s unfolding rank {rank}, expected {expected}"
        # Every state still moves with the joint action (the states are not all alike).
        spread = np.ptp(p.reshape(ns, -1, ns), axis=1).max(axis=1)
        assert spread.min() > 1e-3, f"{structure}: some P(s) barely depends on u: {spread}"


# ---------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("structure", GENERATOR_STRUCTURES)
def test_same_seed_same_instance_and_int_equals_generator(structure: str) -> None:
    args = (3, 4, 3)
    kw: dict[str, Any] = {"reward_rank": 2, "transition_rank": 3, "structure": structure}
    a = generate_mmdp(*args, **kw, rng=42)
    b = generate_mmdp(*args, **kw, rng=42)
    c = generate_mmdp(*args, **kw, rng=np.random.default_rng(42))
    assert_same_mmdp(a, b, "same int seed")
    assert_same_mmdp(a, c, "int seed vs default_rng(seed)")


@pytest.mark.parametrize("structure", GENERATOR_STRUCTURES)
def test_different_seeds_give_different_instances(structure: str) -> None:
    kw: dict[str, Any] = {"reward_rank": 2, "transition_rank": 2, "structure": structure}
    instances = [generate_mmdp(2, 3, 3, **kw, rng=seed) for seed in range(5)]
    for a, b in itertools.combinations(instances, 2):
        # Both the reward and the transition streams depend on the seed.
        assert not np.array_equal(a.reward_factors[0], b.reward_factors[0])
        assert not np.array_equal(a.reward_weights, b.reward_weights)
        assert not all(
            np.array_equal(x, y)
            for x, y in zip(
                (a.next_state_factors, *a.transition_factors),
                (b.next_state_factors, *b.transition_factors),
                strict=True,
            )
        )


def test_rng_none_and_bad_rng() -> None:
    m = generate_mmdp(2, 3, 2, rng=None)
    check_dense_invariants(m, DEFAULT_MIN_PROB, "rng=None")
    for bad in ("seed", -1, 1.5, True):
        with pytest.raises(TypeError, match="'rng'"):
            generate_mmdp(2, 3, 2, rng=bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- immutability
@pytest.fixture
def small_mmdp() -> MMDP:
    return generate_mmdp(2, 3, 2, reward_rank=2, transition_rank=2, rng=0)


def test_arrays_are_read_only(small_mmdp: MMDP) -> None:
    for name, arr in mmdp_arrays(small_mmdp).items():
        assert not arr.flags.writeable, f"{name} is writeable"
        with pytest.raises(ValueError, match="read-only"):
            arr[(0,) * arr.ndim] = 0.5
    assert isinstance(small_mmdp.reward_factors, tuple)
    assert isinstance(small_mmdp.transition_factors, tuple)


@pytest.mark.parametrize(
    "field",
    [*ARRAY_FIELDS, *FACTOR_FIELDS, *SCALAR_FIELDS],
)
def test_attributes_cannot_be_set(small_mmdp: MMDP, field: str) -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(small_mmdp, field, getattr(small_mmdp, field))


def test_constructor_copies_inputs_and_views_are_copies(small_mmdp: MMDP) -> None:
    kw = mmdp_kwargs(small_mmdp)
    m = MMDP(**kw)
    before = {k: v.copy() for k, v in mmdp_arrays(m).items()}
    kw["reward_weights"][:] = 7.0
    kw["reward_factors"][0][:] = 7.0
    kw["next_state_factors"][:] = 7.0
    view = m.reward(0)
    view.weights[:] = 9.0
    view.factors[0][:] = 9.0
    tview = m.transition(1)
    tview.factors[-1][:] = 9.0
    sview = m.transition_slice(0, 1)
    sview.weights[:] = 9.0
    sview.factors[1][:] = 9.0
    for name, arr in mmdp_arrays(m).items():
        np.testing.assert_array_equal(arr, before[name], err_msg=f"{name} changed")


# ---------------------------------------------------------------------------- views agree
AGREE_CASES = [
    pytest.param(structure, n, u, ns, seed, id=f"{structure}-n{n}-U{u}-S{ns}-seed{seed}")
    for structure in STRUCTURES
    for (n, u, ns, seed) in [(1, 4, 3, 0), (2, 3, 2, 1), (3, 2, 4, 2), (3, 4, 3, 3)]
]


@pytest.mark.parametrize(("structure", "n", "u", "ns", "seed"), AGREE_CASES)
def test_views_agree_with_stacked_arrays_and_batched_evaluation(
    structure: str, n: int, u: int, ns: int, seed: int
) -> None:
    m = generate_mmdp(n, u, ns, reward_rank=3, transition_rank=2, structure=structure, rng=seed)
    assert m.action_shape == (u,) * n
    assert m.n_joint_actions == u**n
    cfg = m.config()
    assert (cfg["n_agents"], cfg["n_actions"], cfg["n_states"]) == (n, u, ns)
    assert cfg["structure"] == structure
    assert cfg["transition_components"] == expected_components(structure, 2, ns)
    joint = all_joint_actions(n, u)
    rewards_list, transitions_list = m.rewards, m.transitions
    assert len(rewards_list) == len(transitions_list) == ns
    for s in range(ns):
        ref_r = dense_from_factors(m.reward_weights[s], [f[s] for f in m.reward_factors])
        ref_p = dense_from_factors(
            m.transition_weights[s],
            [f[s] for f in m.transition_factors] + [m.next_state_factors[s]],
        )
        r = to_dense(m.reward(s))
        p = to_dense(m.transition(s))
        np.testing.assert_allclose(r, ref_r, rtol=0, atol=1e-14, err_msg=f"R(s={s})")
        np.testing.assert_allclose(p, ref_p, rtol=0, atol=1e-14, err_msg=f"P(s={s})")
        np.testing.assert_allclose(to_dense(rewards_list[s]), r, rtol=0, atol=0)
        np.testing.assert_allclose(to_dense(transitions_list[s]), p, rtol=0, atol=0)
        for s_next in range(ns):
            sl = to_dense(m.transition_slice(s, s_next))
            np.testing.assert_allclose(
                sl, p[..., s_next], rtol=0, atol=1e-14, err_msg=f"P(s={s}, s'={s_next})"
            )
        # Batched evaluation at every joint action, in a shuffled order.
        order = np.random.default_rng(seed).permutation(joint.shape[0])
        st_ = np.full(joint.shape[0], s)
        got_r = m.reward_at(st_, joint[order])
        got_p = m.next_state_probs(st_, joint[order])
        flat_r = r.reshape(-1)[order]
        flat_p = p.reshape(-1, ns)[order]
        np.testing.assert_allclose(got_r, flat_r, rtol=0, atol=1e-14, err_msg=f"reward_at s={s}")
        np.testing.assert_allclose(
            got_p, flat_p, rtol=0, atol=1e-14, err_msg=f"next_state_probs s={s}"
        )
    # A mixed batch over states, with lists as input.
    rng = np.random.default_rng(seed + 100)
    states = rng.integers(0, ns, size=50)
    actions = rng.integers(0, u, size=(50, n))
    dense_r = np.stack([to_dense(m.reward(s)) for s in range(ns)])
    dense_p = np.stack([to_dense(m.transition(s)) for s in range(ns)])
    idx = (states, *actions.T)
    np.testing.assert_allclose(
        m.reward_at(states.tolist(), actions.tolist()), dense_r[idx], rtol=0, atol=1e-14
    )
    np.testing.assert_allclose(m.next_state_probs(states, actions), dense_p[idx], atol=1e-14)
    counts = m.slice_component_counts()
    assert counts.shape == (ns, ns)
    assert counts.max() <= m.transition_rank
    if structure == "independent":
        expected = reference_slice_counts(ns, 2)
        np.testing.assert_array_equal(
            counts, expected, err_msg="independent: components touching each slice P(s, s')"
        )


def test_batched_evaluation_rejects_bad_batches(small_mmdp: MMDP) -> None:
    m = small_mmdp
    good_s, good_a = np.array([0, 1]), np.array([[0, 1], [2, 0]])
    assert m.reward_at(np.array([], dtype=int), np.zeros((0, 2), dtype=int)).shape == (0,)
    bad = [
        (np.array([[0, 1]]), good_a, "'states' must have shape"),
        (good_s, np.array([0, 1]), "'actions' shape"),
        (good_s, np.array([[0, 1, 0], [0, 0, 0]]), "'actions' shape"),
        (np.array([0, 2]), good_a, r"'states' must hold integers in \[0, 1\]"),
        (np.array([-1, 0]), good_a, r"'states' must hold integers"),
        (np.array([0.0, 1.0]), good_a, r"'states' must hold integers"),
        (good_s, np.array([[0, 3], [0, 0]]), r"'actions' must hold integers in .*\(3, 3\)"),
        (good_s, np.array([[0, -1], [0, 0]]), r"'actions' must hold integers"),
        (good_s, good_a.astype(float), r"'actions' must hold integers"),
    ]
    for states, actions, pattern in bad:
        with pytest.raises(ValueError, match=pattern):
            m.reward_at(states, actions)
        with pytest.raises(ValueError, match=pattern):
            m.next_state_probs(states, actions)


def test_views_reject_bad_state_indices(small_mmdp: MMDP) -> None:
    m = small_mmdp
    for method in (m.reward, m.transition):
        with pytest.raises(ValueError, match="'s'"):
            method(2)
        with pytest.raises(ValueError, match="'s'"):
            method(-1)
        with pytest.raises(TypeError, match="'s'"):
            method(True)
        with pytest.raises(TypeError, match="'s'"):
            method(0.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'s_next'"):
        m.transition_slice(0, 2)
    with pytest.raises(ValueError, match="'s'"):
        m.transition_slice(5, 0)
    assert to_dense(m.reward(np.int64(1))).shape == (3, 3)


# ---------------------------------------------------------------------------- from_cp
@pytest.mark.parametrize("structure", STRUCTURES)
@pytest.mark.parametrize("seed", [0, 3])
def test_from_cp_round_trip(structure: str, seed: int) -> None:
    m = generate_mmdp(3, 3, 3, reward_rank=3, transition_rank=2, structure=structure, rng=seed)
    m2 = MMDP.from_cp(m.rewards, m.transitions, m.gamma, structure=m.structure)
    assert (m2.n_agents, m2.n_actions, m2.n_states) == (m.n_agents, m.n_actions, m.n_states)
    assert m2.gamma == m.gamma
    assert m2.structure == structure
    assert m2.reward_rank == m.reward_rank == 3, "reward_rank not inferred"
    assert m2.transition_rank == int(m.slice_component_counts().max()) == m.transition_rank
    for s in range(m.n_states):
        np.testing.assert_allclose(to_dense(m2.reward(s)), to_dense(m.reward(s)), atol=1e-15)
        np.testing.assert_allclose(
            to_dense(m2.transition(s)), to_dense(m.transition(s)), atol=1e-15
        )
    # Explicit ranks are kept; plain (weights, factors) pairs are accepted too.
    pairs_r = [(r.weights, list(r.factors)) for r in m.rewards]
    pairs_p = [(p.weights, list(p.factors)) for p in m.transitions]
    m3 = MMDP.from_cp(pairs_r, pairs_p, 0.5, reward_rank=5, transition_rank=4)
    assert (m3.reward_rank, m3.transition_rank, m3.gamma) == (5, 4, 0.5)
    assert m3.structure == "custom"


def _hand_built_cp(rng: np.random.Generator) -> tuple[list[CPTensor], list[CPTensor]]:
    """Two states, n = 2, |U| = 3: R ranks 1 and 3, P ranks 1 and 2 (valid by construction)."""
    u = 3
    a, b = rng.random((u, 1)), rng.random((u, 1))
    r0 = CPTensor((np.array([0.8]), [a, b]))
    r1 = CPTensor((np.array([0.2, 0.3, 0.4]), [rng.random((u, 3)), rng.random((u, 3))]))
    q = np.array([[0.3], [0.7]])
    p0 = CPTensor((np.ones(1), [np.ones((u, 1)), np.ones((u, 1)), q]))
    q0, q1 = np.array([0.6, 0.4]), np.array([0.1, 0.9])
    g1, g2 = rng.random(u), rng.random(u)
    p1 = CPTensor(
        (
            np.array([1.0, 0.5]),
            [
                np.column_stack([np.ones(u), g1]),
                np.column_stack([np.ones(u), g2]),
                np.column_stack([q0, q1 - q0]),
            ],
        )
    )
    return [r0, r1], [p0, p1]


def test_from_cp_pads_ranks_and_infers_declared_ranks() -> None:
    rewards, transitions = _hand_built_cp(np.random.default_rng(0))
    m = MMDP.from_cp(rewards, transitions, 0.9)
    assert m.reward_weights.shape == (2, 3)
    assert m.transition_weights.shape == (2, 2)
    assert m.next_state_factors.shape == (2, 2, 2)
    np.testing.assert_array_equal(m.reward_weights[0, 1:], 0.0, err_msg="padding not zero")
    np.testing.assert_array_equal(m.transition_weights[0, 1:], 0.0, err_msg="padding not zero")
    assert (m.reward_rank, m.transition_rank) == (3, 2)
    np.testing.assert_array_equal(m.slice_component_counts(), [[1, 1], [2, 2]])
    for s in range(2):
        np.testing.assert_allclose(
            to_dense(m.reward(s)), to_dense(rewards[s]), atol=1e-15, err_msg=f"R(s={s})"
        )
        np.testing.assert_allclose(
            to_dense(m.transition(s)), to_dense(transitions[s]), atol=1e-15, err_msg=f"P(s={s})"
        )
    check_dense_invariants(m, 0.0, "hand-built")

    # Components with zero weight do not count towards the inferred ranks.
    r_zero = [CPTensor((np.array([0.5, 0.0]), [np.ones((3, 2)), np.ones((3, 2))]))] * 2
    m0 = MMDP.from_cp(r_zero, transitions, 0.9)
    assert m0.reward_rank == 1, "zero-weight reward component counted in the inferred rank"


def test_from_cp_rejects_declared_ranks_below_use() -> None:
    rewards, transitions = _hand_built_cp(np.random.default_rng(1))
    with pytest.raises(ValueError, match="'reward_rank'.*3"):
        MMDP.from_cp(rewards, transitions, 0.9, reward_rank=2)
    with pytest.raises(ValueError, match="'transition_rank'.*2"):
        MMDP.from_cp(rewards, transitions, 0.9, transition_rank=1)


def test_from_cp_rejects_bad_structure_of_inputs() -> None:
    rewards, transitions = _hand_built_cp(np.random.default_rng(2))
    with pytest.raises(ValueError, match="'rewards' and 'transitions'"):
        MMDP.from_cp([], [], 0.9)
    with pytest.raises(ValueError, match="'rewards' and 'transitions'"):
        MMDP.from_cp(rewards, transitions[:1], 0.9)
    uneven = CPTensor((np.ones(1), [np.ones((3, 1)), np.ones((4, 1))]))
    with pytest.raises(ValueError, match=r"rewards\[1\] has shape \(3, 4\)"):
        MMDP.from_cp([rewards[0], uneven], transitions, 0.9)
    with pytest.raises(ValueError, match=r"transitions\[0\]"):  # agents' counts differ
        MMDP.from_cp([uneven, uneven], transitions, 0.9)
    wrong_s = CPTensor((np.ones(1), [np.ones((3, 1)), np.ones((3, 1)), np.ones((3, 1)) / 3]))
    with pytest.raises(ValueError, match=r"transitions\[1\]"):
        MMDP.from_cp(rewards, [transitions[0], wrong_s], 0.9)
    with pytest.raises(TypeError, match=r"rewards\[0\]"):
        MMDP.from_cp([3.0, 3.0], transitions, 0.9)  # type: ignore[list-item]


def _one_state_two_next(next_state: list[float]) -> CPTensor:
    return CPTensor((np.ones(1), [np.ones((2, 1)), np.ones((2, 1)), np.array([next_state]).T]))


def _rewards_2x2(weight: float, states: int = 2) -> list[CPTensor]:
    return [CPTensor((np.array([weight]), [np.ones((2, 1)), np.ones((2, 1))]))] * states


@pytest.mark.parametrize(
    ("next_state", "pattern"),
    [
        ([1.2, -0.2], "Transition probabilities must be non-negative"),
        ([0.5, 0.4], "Transition probabilities must sum to one over s'"),
        ([0.6, 0.6], "Transition probabilities must sum to one over s'"),
    ],
)
def test_bad_transition_probabilities_rejected(next_state: list[float], pattern: str) -> None:
    good = _one_state_two_next([0.5, 0.5])
    bad = _one_state_two_next(next_state)
    MMDP.from_cp(_rewards_2x2(0.5), [good, good], 0.9)  # control: the good one is accepted
    with pytest.raises(ValueError, match=re.escape(pattern)):
        MMDP.from_cp(_rewards_2x2(0.5), [good, bad], 0.9)


@pytest.mark.parametrize("weight", [1.5, 1.0 + 1e-9, -0.1, -1e-9])
def test_rewards_outside_unit_interval_rejected(weight: float) -> None:
    p = _one_state_two_next([0.5, 0.5])
    MMDP.from_cp(_rewards_2x2(1.0), [p, p], 0.9)  # control: exactly 1 is allowed
    with pytest.raises(ValueError, match=r"Rewards must lie in \[0, 1\]"):
        MMDP.from_cp(_rewards_2x2(weight), [p, p], 0.9)


def test_non_normalised_transitions_in_a_large_joint_space_are_rejected() -> None:
    """2^18 joint actions (beyond exhaustive checks): one bad joint action out of 262144.

    Random probes will almost surely miss it; the Gram-matrix normalisation test must not.
    """
    n, u = 18, 2
    e0 = np.zeros((u, 1))
    e0[0] = 1.0
    q0 = np.array([0.5, 0.5])
    factors = [np.column_stack([np.ones(u), e0[:, 0]]) for _ in range(n)]
    bad = CPTensor((np.array([1.0, 1.0]), [*factors, np.column_stack([q0, [0.1, 0.0]])]))
    good = CPTensor((np.array([1.0, 1.0]), [*factors, np.column_stack([q0, [0.1, -0.1]])]))
    rewards = [CPTensor((np.array([0.5]), [np.ones((u, 1)) for _ in range(n)]))] * 2
    m = MMDP.from_cp(rewards, [good, good], 0.9)  # control: sums to one everywhere
    assert m.n_joint_actions == 2**18
    with pytest.raises(ValueError, match="sum to one over s'"):
        MMDP.from_cp(rewards, [good, bad], 0.9)


# ---------------------------------------------------------------------------- bad input: MMDP
def _nan_at(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=float)
    arr[(0,) * arr.ndim] = np.nan
    return arr


def _set(field: str, value: Any) -> Any:
    return lambda kw: {**kw, field: value}


def _replace_factor(field: str, i: int, fn: Any) -> Any:
    def mutate(kw: dict[str, Any]) -> dict[str, Any]:
        facs = list(kw[field])
        facs[i] = fn(facs[i])
        return {**kw, field: tuple(facs)}

    return mutate


BAD_MMDP = [
    ("reward_rank-0", _set("reward_rank", 0), ValueError, "'reward_rank'.*\\[1, inf\\)"),
    ("reward_rank-neg", _set("reward_rank", -2), ValueError, "'reward_rank'"),
    ("transition_rank-0", _set("transition_rank", 0), ValueError, "'transition_rank'"),
    ("reward_rank-bool", _set("reward_rank", True), TypeError, "'reward_rank'"),
    ("reward_rank-float", _set("reward_rank", 2.0), TypeError, "'reward_rank'"),
    ("transition_rank-bool", _set("transition_rank", True), TypeError, "'transition_rank'"),
    ("transition_rank-small", _set("transition_rank", 1), ValueError, "'transition_rank'"),
    ("reward_rank-small", _set("reward_rank", 1), ValueError, "'reward_rank'"),
    ("gamma-1", _set("gamma", 1.0), ValueError, "'gamma'.*\\[0.0, 1.0\\)"),
    ("gamma-neg", _set("gamma", -0.1), ValueError, "'gamma'"),
    ("gamma-nan", _set("gamma", float("nan")), ValueError, "'gamma'"),
    ("gamma-inf", _set("gamma", float("inf")), ValueError, "'gamma'"),
    ("gamma-str", _set("gamma", "0.9"), TypeError, "'gamma'"),
    ("gamma-bool", _set("gamma", False), TypeError, "'gamma'"),
    ("structure-int", _set("structure", 3), TypeError, "'structure'"),
    (
        "nan-reward_factors",
        _replace_factor("reward_factors", 1, _nan_at),
        ValueError,
        r"'reward_factors\[1\]'.*NaN",
    ),
    (
        "nan-transition_factors",
        _replace_factor("transition_factors", 0, _nan_at),
        ValueError,
        r"'transition_factors\[0\]'.*NaN",
    ),
    (
        "nan-reward_weights",
        lambda kw: {**kw, "reward_weights": _nan_at(kw["reward_weights"])},
        ValueError,
        "'reward_weights'.*NaN",
    ),
    (
        "inf-next_state_factors",
        lambda kw: {**kw, "next_state_factors": kw["next_state_factors"] * np.inf},
        ValueError,
        "'next_state_factors'.*infinity",
    ),
    (
        "reward_weights-1d",
        lambda kw: {**kw, "reward_weights": kw["reward_weights"][0]},
        ValueError,
        "'reward_weights'.*2-d",
    ),
    (
        "reward_factor-wrong-U",
        _replace_factor("reward_factors", 1, lambda f: f[:, :2]),
        ValueError,
        r"transition_factors\[1\] must have shape .* like reward_factors\[1\]",
    ),
    (
        "reward_factor-wrong-K",
        _replace_factor("reward_factors", 0, lambda f: f[:, :, :1]),
        ValueError,
        r"reward_factors\[0\] must have shape",
    ),
    (
        "transition_factors-fewer-agents",
        lambda kw: {**kw, "transition_factors": kw["transition_factors"][:1]},
        ValueError,
        "transition_factors has 1",
    ),
    (
        "transition_factor-wrong-S",
        _replace_factor("transition_factors", 0, lambda f: f[:1]),
        ValueError,
        r"transition_factors\[0\] must have shape",
    ),
    (
        "next_state_factors-wrong-shape",
        lambda kw: {**kw, "next_state_factors": kw["next_state_factors"][:, :1]},
        ValueError,
        "next_state_factors must have shape",
    ),
    (
        "transition_weights-wrong-S",
        lambda kw: {**kw, "transition_weights": kw["transition_weights"][:1]},
        ValueError,
        "transition_weights must have shape",
    ),
    (
        "reward_factors-ndarray",
        lambda kw: {**kw, "reward_factors": np.stack(kw["reward_factors"])},
        TypeError,
        "'reward_factors'",
    ),
    (
        "transition_factors-empty",
        _set("transition_factors", ()),
        TypeError,
        "'transition_factors'",
    ),
    (
        "reward_weights-str",
        _set("reward_weights", [["a", "b"]]),
        TypeError,
        "'reward_weights'",
    ),
    (
        "negative-probability",
        lambda kw: {
            **kw,
            "next_state_factors": kw["next_state_factors"] * np.array([1.0, -1.0])[None, :, None],
        },
        ValueError,
        "Transition probabilities must be non-negative",
    ),
    (
        "rewards-above-one",
        lambda kw: {**kw, "reward_weights": kw["reward_weights"] * 3.0},
        ValueError,
        r"Rewards must lie in \[0, 1\]",
    ),
]


@pytest.mark.parametrize(
    ("mutate", "exc", "pattern"),
    [pytest.param(m, e, p, id=i) for i, m, e, p in BAD_MMDP],
)
def test_mmdp_constructor_rejects_bad_input(mutate: Any, exc: type, pattern: str) -> None:
    base = generate_mmdp(2, 3, 2, reward_rank=2, transition_rank=2, structure="mixture", rng=9)
    MMDP(**mmdp_kwargs(base))  # control: unmodified arguments are accepted
    with pytest.raises(exc, match=pattern):
        MMDP(**mutate(mmdp_kwargs(base)))


BAD_GENERATE = [
    ({"n_agents": 0}, ValueError, "'n_agents' parameter of generate_mmdp"),
    ({"n_actions": 0}, ValueError, "'n_actions'"),
    ({"n_states": 0}, ValueError, "'n_states'"),
    ({"n_agents": True}, TypeError, "'n_agents'"),
    ({"n_actions": 3.0}, TypeError, "'n_actions'"),
    ({"n_states": "2"}, TypeError, "'n_states'"),
    ({"reward_rank": 0}, ValueError, r"'reward_rank'.*\[1, 1000\].*Got 0"),
    ({"transition_rank": -1}, ValueError, "'transition_rank'"),
    ({"reward_rank": True}, TypeError, "'reward_rank'"),
    ({"transition_rank": 2.0}, TypeError, "'transition_rank'"),
    ({"gamma": 1.0}, ValueError, "'gamma'"),
    ({"gamma": -0.5}, ValueError, "'gamma'"),
    ({"gamma": float("nan")}, ValueError, "'gamma'"),
    ({"gamma": True}, TypeError, "'gamma'"),
    ({"structure": "mix"}, ValueError, "'structure'.*'mixture', 'independent', 'shared'"),
    ({"structure": "Mixture"}, ValueError, "'structure'"),
    ({"structure": None}, ValueError, "'structure'"),
    ({"min_prob": -0.1}, ValueError, "'min_prob'"),
    ({"min_prob": 0.5}, ValueError, "'min_prob'"),  # 1/|S| with |S| = 2
    ({"min_prob": float("nan")}, ValueError, "'min_prob'"),
]


@pytest.mark.parametrize(("overrides", "exc", "pattern"), BAD_GENERATE)
def test_generate_mmdp_rejects_bad_input(
    overrides: dict[str, Any], exc: type, pattern: str
) -> None:
    kw: dict[str, Any] = {"n_agents": 2, "n_actions": 3, "n_states": 2, "rng": 0}
    generate_mmdp(**kw)  # control
    with pytest.raises(exc, match=pattern):
        generate_mmdp(**{**kw, **overrides})


# ---------------------------------------------------------------------------- tensor games
@pytest.mark.parametrize(
    ("n", "u", "k"), [(1, 5, 1), (2, 3, 1), (2, 4, 3), (3, 4, 2), (4, 3, 4), (5, 2, 2)]
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tensor_game(n: int, u: int, k: int, seed: int) -> None:
    g = tensor_game(n, u, k, rng=seed)
    label = f"tensor_game(n={n}, U={u}, k={k}, seed={seed})"
    assert (g.n_states, g.gamma, g.structure) == (1, 0.0, "game"), label
    assert (g.n_agents, g.n_actions, g.reward_rank) == (n, u, k), label
    r = to_dense(g.reward(0))
    assert r.min() >= 0.0, f"{label}: negative reward {r.min():.3g}"
    assert abs(r.max() - 1.0) <= GAME_MAX_TOL, f"{label}: max reward {r.max():.17g} != 1"
    best = np.unravel_index(int(np.argmax(r)), r.shape)
    at_best = g.reward_at(np.array([0]), np.array([best]))
    assert abs(at_best[0] - 1.0) <= GAME_MAX_TOL, label
    p = to_dense(g.transition(0))
    np.testing.assert_array_equal(p, 1.0, err_msg=f"{label}: the single state must self-loop")
    for how, mat in unfoldings(r).items():
        assert numerical_rank(mat) <= k, f"{label}: {how} rank > {k}"
    same = tensor_game(n, u, k, rng=seed)
    assert_same_mmdp(g, same, label)
    assert_same_mmdp(g, tensor_game(n, u, k, rng=np.random.default_rng(seed)), label)
    other = tensor_game(n, u, k, rng=seed + 10)
    assert not np.array_equal(other.reward_factors[0], g.reward_factors[0]), label


def test_tensor_game_bad_input() -> None:
    with pytest.raises(ValueError, match="'rank' parameter of tensor_game"):
        tensor_game(2, 3, 0, rng=0)
    with pytest.raises(ValueError, match="'n_agents'"):
        tensor_game(0, 3, 1, rng=0)
    with pytest.raises(TypeError, match="'n_actions'"):
        tensor_game(2, 3.0, 1, rng=0)  # type: ignore[arg-type]
    with pytest.raises(DenseSizeError, match="max_entries"):
        tensor_game(6, 10, 2, rng=0, max_entries=10**5)


# ---------------------------------------------------------------------------- files
FILE_CASES = [
    pytest.param(lambda: generate_mmdp(2, 3, 3, structure="mixture", rng=1), id="mixture"),
    pytest.param(
        lambda: generate_mmdp(3, 2, 3, transition_rank=3, structure="independent", rng=2),
        id="independent",
    ),
    pytest.param(
        lambda: generate_mmdp(3, 2, 4, transition_rank=3, structure="shared", rng=4), id="shared"
    ),
    pytest.param(lambda: tensor_game(3, 3, 2, rng=3), id="game"),
]


@pytest.mark.parametrize("make", FILE_CASES)
def test_save_load_round_trip(tmp_path: Path, make: Any) -> None:
    m = make()
    path = tmp_path / "instance.npz"
    out = save_mmdp(m, path)
    assert Path(out) == path
    assert path.is_file()
    loaded = load_mmdp(path)
    assert_same_mmdp(loaded, m, "round trip")
    assert loaded.config() == m.config()
    assert_same_mmdp(load_mmdp(str(path)), m, "round trip through a str path")
    # Overwriting an existing file replaces it.
    m2 = generate_mmdp(2, 2, 2, rng=99)
    save_mmdp(m2, str(path))
    assert_same_mmdp(load_mmdp(path), m2, "overwrite")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["instance.npz"]


def test_save_rejects_non_mmdp_and_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match="'mmdp'"):
        save_mmdp("not an mmdp", tmp_path / "x.npz")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="does not exist"):
        save_mmdp(generate_mmdp(2, 2, 2, rng=0), tmp_path / "nowhere" / "x.npz")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()])
def test_save_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, error: Any) -> None:
    first = generate_mmdp(2, 3, 2, rng=0)
    path = tmp_path / "instance.npz"
    save_mmdp(first, path)
    before = path.read_bytes()

    def broken(fh: Any, **arrays: Any) -> None:
        fh.write(b"PK half-written archive")
        raise error

    monkeypatch.setattr(np, "savez_compressed", broken)
    with pytest.raises(type(error)):
        save_mmdp(generate_mmdp(2, 3, 2, rng=1), path)
    with pytest.raises(type(error)):
        save_mmdp(first, tmp_path / "new.npz")
    monkeypatch.undo()
    assert path.read_bytes() == before, "the previous file was modified by a failed save"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["instance.npz"], "leftover files"
    assert_same_mmdp(load_mmdp(path), first, "after failed save")


def _saved_fields(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rewrite(src: Path, dst: Path, **changes: Any) -> Path:
    """Copy an MMDP file, changing (or with ``None``, dropping) some fields."""
    fields = _saved_fields(src)
    for key, value in changes.items():
        if value is None:
            fields.pop(key)
        else:
            fields[key] = value
    np.savez(dst, **fields)
    return dst


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    # transition_rank 1 mixture: next_state_factors[s, :, 0] is the distribution q_0 itself.
    m = generate_mmdp(2, 3, 2, reward_rank=2, transition_rank=1, rng=4)
    return save_mmdp(m, tmp_path / "good.npz")


def test_load_rejects_missing_and_foreign_files(tmp_path: Path, saved: Path) -> None:
    load_mmdp(saved)  # control
    with pytest.raises(ValueError, match="does not exist"):
        load_mmdp(tmp_path / "absent.npz")
    with pytest.raises(ValueError, match="is a directory"):
        load_mmdp(tmp_path)  # a directory is not a file, and the message says so
    junk = tmp_path / "junk.npz"
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match="not a tesseract-mb MMDP file"):
        load_mmdp(junk)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(saved.read_bytes()[: saved.stat().st_size // 2])
    with pytest.raises(ValueError, match="not a tesseract-mb MMDP file"):
        load_mmdp(truncated)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, weights=np.ones(3), data=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="not a tesseract-mb MMDP file.*format tag"):
        load_mmdp(foreign)
    npy = tmp_path / "plain.npy"
    np.save(npy, np.ones(4))
    with pytest.raises(ValueError, match="not a tesseract-mb MMDP file"):
        load_mmdp(npy)
    other_format = _rewrite(saved, tmp_path / "dataset.npz", format=np.array("tesseract-mb/data"))
    with pytest.raises(ValueError, match="format tag 'tesseract-mb/data'"):
        load_mmdp(other_format)


@pytest.mark.parametrize("version", [0, MMDP_RAGGED_FORMAT_VERSION + 1, 99])
def test_load_rejects_wrong_format_version(tmp_path: Path, saved: Path, version: int) -> None:
    bad = _rewrite(saved, tmp_path / "v.npz", format_version=np.array(version))
    with pytest.raises(ValueError, match=f"format version {version}"):
        load_mmdp(bad)
    no_version = _rewrite(saved, tmp_path / "nov.npz", format_version=None)
    with pytest.raises(ValueError, match="format version None"):
        load_mmdp(no_version)


@pytest.mark.parametrize(
    "field",
    [
        "reward_weights",
        "reward_factors",
        "transition_weights",
        "transition_factors",
        "next_state_factors",
        "gamma",
        "reward_rank",
        "transition_rank",
        "structure",
    ],
)
def test_load_rejects_missing_fields(tmp_path: Path, saved: Path, field: str) -> None:
    bad = _rewrite(saved, tmp_path / "missing.npz", **{field: None})
    with pytest.raises(ValueError, match=rf"missing the fields \['{field}'\]"):
        load_mmdp(bad)


def _edit(field: str, fn: Any) -> Any:
    return lambda fields: {field: fn(np.array(fields[field]))}


def _negative_q0(nsf: np.ndarray) -> np.ndarray:
    nsf[0, :, 0] = [1.5, -0.5]  # still sums to one, but negative
    return nsf


def _nan_first(a: np.ndarray) -> np.ndarray:
    a[(0,) * a.ndim] = np.nan
    return a


EDITS = [
    ("negative-probability", _edit("next_state_factors", _negative_q0), "non-negative"),
    ("not-normalised", _edit("next_state_factors", lambda a: a * 1.01), "sum to one"),
    ("rewards-above-one", _edit("reward_weights", lambda a: a * 3.0), r"Rewards must lie"),
    ("nan-reward-factor", _edit("reward_factors", _nan_first), "NaN"),
    ("inf-transition-weight", _edit("transition_weights", lambda a: a * np.inf), "infinity"),
    ("gamma-one", _edit("gamma", lambda a: np.array(1.0)), "'gamma'"),
    ("gamma-string", _edit("gamma", lambda a: np.array("high")), "'gamma'"),
    ("reward_rank-zero", _edit("reward_rank", lambda a: np.array(0)), "'reward_rank'"),
    ("reward_rank-fraction", _edit("reward_rank", lambda a: np.array(2.5)), "'reward_rank'"),
    ("transition_rank-bool", _edit("transition_rank", lambda a: np.array(True)), "'transition"),
    ("structure-number", _edit("structure", lambda a: np.array(3)), "'structure'"),
    ("reward_weights-wrong-K", _edit("reward_weights", lambda a: a[:, :1]), "reward_factors"),
    ("reward_factors-3d", _edit("reward_factors", lambda a: a[0]), "3-d array"),
    ("next_state-wrong-shape", _edit("next_state_factors", lambda a: a[:, :1]), "shape"),
]


@pytest.mark.parametrize(("edit", "pattern"), [pytest.param(e, p, id=i) for i, e, p in EDITS])
def test_load_rejects_edited_invalid_arrays(
    tmp_path: Path, saved: Path, edit: Any, pattern: str
) -> None:
    bad = _rewrite(saved, tmp_path / "edited.npz", **edit(_saved_fields(saved)))
    with pytest.raises(ValueError, match=f"is invalid: .*{pattern}"):
        load_mmdp(bad)


class _Payload:
    """Unpickling this runs code that writes a marker file: proof that a pickle was loaded."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, ...]:
        code = f"import pathlib; pathlib.Path({self.marker!r}).write_text('pickle executed')"
        return (exec, (code,))


def test_load_never_unpickles(tmp_path: Path, saved: Path) -> None:
    marker = tmp_path / "marker.txt"
    fields = _saved_fields(saved)
    evil = tmp_path / "evil.npz"
    fields["reward_weights"] = np.array([_Payload(marker)], dtype=object)
    np.savez(evil, **fields)  # object arrays are pickled
    # Control: the payload does execute when numpy is allowed to unpickle.
    with np.load(evil, allow_pickle=True) as z:
        _ = z["reward_weights"]
    assert marker.exists(), "control failed: the payload did not run"
    marker.unlink()

    with pytest.raises(ValueError, match="not a tesseract-mb MMDP file"):
        load_mmdp(evil)
    assert not marker.exists(), "load_mmdp executed a pickle"

    raw = tmp_path / "raw.npz"
    raw.write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(ValueError, match="not a tesseract-mb MMDP file"):
        load_mmdp(raw)
    assert not marker.exists(), "load_mmdp executed a pickle"


def test_saved_file_holds_format_tag_and_no_objects(saved: Path) -> None:
    fields = _saved_fields(saved)  # allow_pickle=False: would raise on an object array
    assert str(fields["format"]) == MMDP_FORMAT
    assert int(fields["format_version"]) == MMDP_FORMAT_VERSION
    assert all(a.dtype != object for a in fields.values())


def test_a_zip_bomb_npz_is_refused_before_it_is_inflated(tmp_path) -> None:
    import time
    import tracemalloc

    from tesseract_mb.mmdp import load_mmdp

    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, format=np.array("tesseract-mb-mmdp"), zeros=np.zeros(2**24))
    assert bomb.stat().st_size < 2**20  # 128 MiB of zeros in about 130 kB
    tracemalloc.start()
    start = time.perf_counter()
    with pytest.raises(ValueError, match="zip bomb"):
        load_mmdp(bomb)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 64 * 2**20, f"{peak / 2**20:.0f} MiB allocated before refusing"
    assert time.perf_counter() - start < 5.0


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("structure", np.array("nonsense"), "'structure' must be one of"),
        ("structure", np.array(3), "'structure' must be one of"),
        ("reward_weights", "complex", "real floats"),
        ("reward_weights", "int8", "real floats"),
        ("reward_weights", "str", "real floats"),
    ],
)
def test_load_refuses_odd_dtypes_and_unknown_structures(
    tmp_path: Path, saved: Path, field: str, value: Any, says: str
) -> None:
    from tesseract_mb.mmdp import load_mmdp

    with np.load(saved, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    if isinstance(value, str):
        data[field] = data[field].astype({"complex": complex, "int8": np.int8, "str": str}[value])
    else:
        data[field] = value
    bad = tmp_path / "bad.npz"
    np.savez(bad, **data)
    with pytest.raises(ValueError, match=says):
        load_mmdp(bad)
