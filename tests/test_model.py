"""``estimate_model``: exact row normalisation, diagnostics, fallbacks, accuracy, bad input.

Also the two helpers it rests on: ``row_sum_deviation`` (against dense row sums) and
``degrees_of_freedom`` (against the numerical rank of the CP parametrisation's Jacobian).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any

import numpy as np
import pytest

from tesseract_mb import (
    Dataset,
    fit_tabular,
    generate_mmdp,
    joint_probability,
    model_errors,
    random_policy,
    sample_transitions,
    uniform_policy,
)
from tesseract_mb.cp import CPTensor, evaluate_fibers, random_cp, to_dense
from tesseract_mb.estimators.als import ConvergenceWarning
from tesseract_mb.estimators.model import (
    CPModel,
    InsufficientDataWarning,
    ModelDiagnostics,
    degrees_of_freedom,
    estimate_model,
    row_sum_deviation,
)
from tesseract_mb.estimators.observations import group_observations


def fit_model(data: Dataset, **kw: Any) -> CPModel:
    """estimate_model, tolerating ConvergenceWarning only (its final ALS refits may stop at
    their fixed max_iter on slowly converging problems; the CLI ignores it too)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return estimate_model(data, **kw)


def all_joint_actions(shape: tuple[int, ...]) -> np.ndarray:
    return np.stack(np.unravel_index(np.arange(math.prod(shape)), shape), axis=1)


# ---------------------------------------------------------------------- helpers
@pytest.mark.parametrize(("k", "n", "u"), [(1, 2, 3), (2, 3, 4), (3, 3, 3), (2, 4, 3)])
def test_degrees_of_freedom_is_the_jacobian_rank(k: int, n: int, u: int) -> None:
    """D = k (n |U| - n + 1) is the generic rank of d vec(T) / d (factors)."""
    rng = np.random.default_rng(0)
    factors = [rng.standard_normal((u, k)) for _ in range(n)]
    cols = []
    for i in range(n):
        for a in range(u):
            for r in range(k):
                grad = [f.copy() for f in factors]
                grad[i] = np.zeros_like(factors[i])
                grad[i][a, r] = 1.0
                # Only component r depends on factors[i][a, r].
                w = np.zeros(k)
                w[r] = 1.0
                cols.append(to_dense(CPTensor((w, grad))).ravel())
    jac = np.column_stack(cols)
    rank = int(np.linalg.matrix_rank(jac, tol=1e-9 * np.linalg.norm(jac, 2)))
    assert degrees_of_freedom(k, n, u) == rank == k * (n * u - n + 1)


@pytest.mark.parametrize("seed", range(4))
def test_row_sum_deviation_equals_dense(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = random_cp((3, 4, 2, 3), 3, rng=rng, nonnegative=True)
    dense = to_dense(p).sum(axis=-1) - 1.0
    want = math.sqrt(float(np.mean(dense**2)))
    assert row_sum_deviation(p) == pytest.approx(want, rel=1e-9)


def test_row_sum_deviation_of_an_exact_intercept_fit_is_rounding() -> None:
    """q_0 (sums to one) with constant action factors plus zero-sum components: exactly 0."""
    rng = np.random.default_rng(1)
    q0 = rng.dirichlet(np.ones(4))
    free = rng.standard_normal((4, 2))
    free -= free.mean(axis=0)
    acts = [np.hstack([np.ones((5, 1)), rng.random((5, 2))]) for _ in range(6)]
    p = CPTensor((np.array([1.0, 3.0, 0.5]), [*acts, np.column_stack([q0, free])]))
    assert row_sum_deviation(p) < 1e-14


# ---------------------------------------------------------------------- rows, diagnostics
@pytest.fixture(scope="module")
def small() -> dict[str, Any]:
    # 27 joint actions per state, D(2) = 14: rank 2 is identifiable, densifying is cheap.
    m = generate_mmdp(3, 3, 3, rng=0)
    data = sample_transitions(m, random_policy(3, 3, 3, delta=0.1, rng=1), 3000, rng=2)
    return {
        "mmdp": m,
        "data": data,
        "est": fit_model(data, reward_rank=2, transition_rank=2, rng=3),
    }


def test_transition_rows_sum_to_one_for_every_joint_action(small: dict[str, Any]) -> None:
    est = small["est"]
    for s, p in enumerate(est.transitions):
        dense = to_dense(p)
        assert dense.shape == (3, 3, 3, 3)
        dev = np.abs(dense.sum(axis=-1) - 1.0).max()
        assert dev < 1e-12, f"state {s}: fibres of P-hat off by {dev:.2e}"
    assert np.all(est.diagnostics.row_sum_rms < 1e-9)


def test_diagnostics_are_consistent(small: dict[str, Any]) -> None:
    data, est = small["data"], small["est"]
    diag = est.diagnostics
    assert isinstance(diag, ModelDiagnostics)
    np.testing.assert_array_equal(diag.state_counts, data.state_counts())
    assert int(diag.state_counts.sum()) == data.n_samples
    obs = group_observations(data)
    np.testing.assert_array_equal(diag.distinct_counts, [o.n_distinct for o in obs.states])
    assert diag.unvisited == ()
    assert diag.fallback_states == ()
    np.testing.assert_array_equal(diag.reward_ranks, 2)
    np.testing.assert_array_equal(diag.transition_ranks, 2)
    for s, p in enumerate(est.transitions):
        fib = evaluate_fibers(p, obs[s].coords)
        assert diag.min_probability[s] <= fib.min() + 1e-15
        # Rows sum to one exactly, so Lemma 1's f is one to rounding.
        np.testing.assert_allclose(diag.f_range[s], 1.0, rtol=0, atol=1e-12)
        assert diag.row_sum_rms[s] == pytest.approx(row_sum_deviation(p), abs=1e-15)
    summary = diag.summary()
    assert summary["unvisited_states"] == []
    assert summary["max_row_sum_rms"] < 1e-9
    assert summary["min_probability"] == pytest.approx(float(diag.min_probability.min()))
    assert isinstance(est, CPModel)
    assert (est.method, est.reward_rank, est.transition_rank) == ("als", 2, 2)


def test_estimate_model_is_deterministic(small: dict[str, Any]) -> None:
    again = fit_model(small["data"], reward_rank=2, transition_rank=2, rng=3)
    for a, b in zip(small["est"].rewards, again.rewards, strict=True):
        np.testing.assert_array_equal(a.weights, b.weights)
        for fa, fb in zip(a.factors, b.factors, strict=True):
            np.testing.assert_array_equal(fa, fb)


# ---------------------------------------------------------------------- fallbacks
def hand_dataset(per_state: list[int], ns: int, n: int, nu: int, seed: int) -> Dataset:
    """State s is the current state of ``per_state[s]`` samples, on a limited action set."""
    rng = np.random.default_rng(seed)
    states = np.repeat(np.arange(len(per_state)), per_state)
    size = states.shape[0]
    actions = rng.integers(0, nu, (size, n))
    pi = uniform_policy(ns, n, nu)
    return Dataset(
        states=states,
        actions=actions,
        rewards=rng.random(size),
        next_states=rng.integers(0, ns, size),
        behaviour_prob=joint_probability(pi, states, actions),
        policies=pi[None],
        policy_index=np.zeros(size, np.int64),
        chain=np.zeros(size, np.int64),
        n_states=ns,
        n_actions=nu,
    )


def test_unvisited_state_falls_back_and_warns() -> None:
    data = hand_dataset([600, 600], ns=3, n=2, nu=3, seed=0)
    with pytest.warns(InsufficientDataWarning, match="State 2 was never visited") as record:
        est = fit_model(data, reward_rank=1, transition_rank=2, rng=0)
    assert all("State 2" in str(w.message) for w in record), [str(w.message) for w in record]
    diag = est.diagnostics
    assert diag.unvisited == (2,)
    assert diag.fallback_states == (2,)
    assert (diag.reward_ranks[2], diag.transition_ranks[2]) == (0, 1)
    assert np.isnan(diag.reward_ridges[2])
    assert np.isnan(diag.transition_ridges[2])
    np.testing.assert_allclose(to_dense(est.rewards[2]), data.rewards.mean(), rtol=1e-13)
    freq = np.bincount(data.next_states, minlength=3) / data.n_samples
    fib = to_dense(est.transitions[2]).reshape(-1, 3)
    np.testing.assert_allclose(fib, np.broadcast_to(freq, fib.shape), rtol=1e-13)
    assert diag.state_counts[2] == 0


def test_too_few_distinct_joint_actions_reduce_the_rank() -> None:
    """n = 3, |U| = 4: D(1) = 10, D(2) = 20. State 1 sees 10..19 distinct joint actions,
    state 2 fewer than 10."""
    n, nu = 3, 4
    assert (degrees_of_freedom(1, n, nu), degrees_of_freedom(2, n, nu)) == (10, 20)
    data = hand_dataset([3000, 14, 6], ns=3, n=n, nu=nu, seed=3)
    distinct = [o.n_distinct for o in group_observations(data).states]
    assert distinct[0] >= 60
    assert 10 <= distinct[1] < 20
    assert distinct[2] < 10
    with pytest.warns(InsufficientDataWarning) as record:
        est = fit_model(data, reward_rank=2, transition_rank=3, rng=0)
    msgs = [str(w.message) for w in record]
    assert len(msgs) == 2, msgs
    assert msgs[0].startswith(f"State 1 has {distinct[1]} distinct joint actions"), msgs
    assert "rank 1" in msgs[0]
    assert msgs[1].startswith(f"State 2 has {distinct[2]} distinct joint actions"), msgs
    assert "rank 0" in msgs[1]
    diag = est.diagnostics
    assert diag.fallback_states == (1, 2)
    np.testing.assert_array_equal(diag.reward_ranks, [2, 1, 0])
    np.testing.assert_array_equal(diag.transition_ranks, [3, 2, 1])
    assert diag.reward_ridges[2] == np.inf  # the constant tensor
    # Whatever the rank, every fibre is a distribution.
    for p in est.transitions:
        assert np.abs(to_dense(p).sum(axis=-1) - 1.0).max() < 1e-12
    # The rank-0 reward is the state's mean reward.
    mean2 = data.rewards[data.states == 2].mean()
    np.testing.assert_allclose(to_dense(est.rewards[2]), mean2, rtol=1e-13)


# ---------------------------------------------------------------------- accuracy
@pytest.mark.parametrize(
    ("structure", "model_rank", "transition_rank"),
    [
        ("mixture", 2, 2),
        # Cyclic edges with k2 = 3 on |S| = 3: one gate per edge, so P(s) has 1 + |S| = 4
        # components (intercept + three gated zero-sum directions), fitted with exactly that
        # many. Fewer are measured a little more accurate at N = 20000 (P-hat error 0.127 with
        # 2, 0.122 with 3, 0.148 with 4, 0.150 with 5): the gates are weak next to the noise.
        ("independent", 3, 4),
    ],
)
def test_als_is_well_below_tabular(structure: str, model_rank: int, transition_rank: int) -> None:
    m = generate_mmdp(4, 6, 3, transition_rank=model_rank, structure=structure, rng=0)
    assert m.transition_weights.shape[1] == (2 if structure == "mixture" else 4)
    data = sample_transitions(m, random_policy(3, 4, 6, delta=0.1, rng=1), 20000, rng=2)
    est = fit_model(data, reward_rank=m.reward_rank, transition_rank=transition_rank, rng=3)
    als = model_errors(m, est)
    tab = model_errors(m, fit_tabular(data))
    # Measured: mixture R 0.063 / P 0.059 (tabular 0.635 / 0.619), independent R 0.063 /
    # P 0.148 (tabular 0.613 / 0.704).
    assert als.reward_relative < 0.3 * tab.reward_relative, (
        f"{structure}: reward {als.reward_relative:.3f} vs tabular {tab.reward_relative:.3f}"
    )
    assert als.transition_relative < 0.3 * tab.transition_relative, (
        f"{structure}: transition {als.transition_relative:.3f} vs {tab.transition_relative:.3f}"
    )
    assert np.all(est.diagnostics.row_sum_rms < 1e-9)


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kw", "error", "match"),
    [
        ({"reward_rank": 0}, ValueError, "'reward_rank' parameter of estimate_model"),
        ({"reward_rank": 1.5}, TypeError, "'reward_rank'"),
        ({"transition_rank": 0}, ValueError, "'transition_rank' parameter of estimate_model"),
        ({"method": "tensor"}, ValueError, "'method' parameter of estimate_model"),
        ({"rule": "median"}, ValueError, "'rule' parameter of estimate_model"),
        ({"method": "als-mom", "rule": "cluster"}, ValueError, "'cluster' rule.*'eps'"),
        (
            {"method": "als-mom", "rule": "cluster", "eps": -1.0},
            ValueError,
            "'eps' parameter of estimate_model",
        ),
        ({"n_folds": 2}, ValueError, "'n_folds'"),
        ({"holdout": 0.9}, ValueError, "'holdout'"),
        ({"rng": "seed"}, TypeError, "'rng'"),
    ],
)
def test_bad_parameters(small: dict[str, Any], kw: dict[str, Any], error: type, match: str) -> None:
    args = {"reward_rank": 2, "transition_rank": 2, **kw}
    with pytest.raises(error, match=match):
        estimate_model(small["data"], **args)


@pytest.mark.parametrize("bad", [None, {"states": [0]}, "data.npz"])
def test_non_dataset_is_a_type_error(bad: Any) -> None:
    with pytest.raises(TypeError, match="'dataset' parameter of estimate_model must be a Dataset"):
        estimate_model(bad, reward_rank=1, transition_rank=1)


def test_empty_dataset_is_rejected() -> None:
    data = hand_dataset([0, 0], ns=2, n=2, nu=3, seed=0)
    with pytest.raises(ValueError, match="'dataset'.*no samples"):
        estimate_model(data, reward_rank=1, transition_rank=1)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_rewards_cannot_be_built(bad: float) -> None:
    d = hand_dataset([20, 20], ns=2, n=2, nu=3, seed=0)
    rewards = d.rewards.copy()
    rewards[3] = bad
    with pytest.raises(ValueError, match="'rewards'"):
        dataclasses.replace(d, rewards=rewards)  # re-validated on construction


@pytest.mark.parametrize(("distinct", "fitted"), [(20, 2), (19, 1), (10, 1), (9, 0)])
def test_identifiability_boundary_is_exact(distinct: int, fitted: int) -> None:
    """n = 3, |U| = 4: D(k) = k (n |U| - n + 1) = 10 k. A state with exactly D(2) = 20
    distinct joint actions is fitted at rank 2; with D(2) - 1 = 19 it falls back to rank 1,
    with 9 to the constant (rank 0)."""
    rng = np.random.default_rng(distinct)
    flat = rng.choice(64, size=distinct, replace=False)
    actions = np.stack(np.unravel_index(np.repeat(flat, 3), (4, 4, 4)), axis=1)
    m = len(actions)
    data = Dataset.from_arrays(
        np.zeros(m, dtype=int),
        actions,
        rng.random(m),
        np.zeros(m, dtype=int),
        n_states=1,
        n_actions=4,
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = estimate_model(data, reward_rank=2, transition_rank=2, rng=0)
    assert est.diagnostics.distinct_counts.tolist() == [distinct]
    assert est.diagnostics.reward_ranks.tolist() == [fitted]
    scarce = [w for w in caught if issubclass(w.category, InsufficientDataWarning)]
    assert bool(scarce) == (fitted < 2)
    assert est.diagnostics.fallback_states == (() if fitted == 2 else (0,))


@pytest.mark.parametrize("eps", [float("nan"), -1.0, 0.0, "0.9"])
def test_a_bad_eps_is_refused_whatever_the_method(eps: Any) -> None:
    m = generate_mmdp(3, 4, 2, rng=0)
    data = sample_transitions(m, uniform_policy(2, 3, 4), 500, rng=1)
    with pytest.raises((ValueError, TypeError), match="'eps'"):
        estimate_model(data, reward_rank=2, transition_rank=2, eps=eps)
