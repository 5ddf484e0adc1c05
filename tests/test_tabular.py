"""The tabular baseline (``fit_tabular``) and the model errors (``model_errors``).

Every sparse / CP-form result is checked against a brute-force or dense NumPy reference on
small problems; the statistical tests use fixed seeds with tolerances justified inline.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from tesseract_mb import (
    MMDP,
    Dataset,
    SparseTensor,
    TabularModel,
    fit_tabular,
    generate_mmdp,
    joint_probability,
    model_errors,
    random_policy,
    sample_transitions,
    uniform_policy,
)
from tesseract_mb.cp import CPTensor, scale, to_dense

REWARD_FILLS: list[str | float] = ["zero", "mean", 0.37, -1.5]
TRANSITION_FILLS = ["uniform", "marginal", "zero"]


# ---------------------------------------------------------------------- problems
@dataclass(frozen=True)
class Problem:
    mmdp: MMDP
    data: Dataset


def sampled_problem(
    n: int,
    nu: int,
    ns: int,
    n_samples: int,
    *,
    noise: str = "bernoulli",
    seed: int = 0,
    uniform: bool = False,
) -> Problem:
    m = generate_mmdp(n, nu, ns, rng=seed)
    if uniform:
        pi = uniform_policy(ns, n, nu)
    else:
        pi = random_policy(ns, n, nu, delta=0.05, rng=seed + 1)
    return Problem(m, sample_transitions(m, pi, n_samples, reward_noise=noise, rng=seed + 2))


def unvisited_state_problem() -> Problem:
    """A hand-built dataset in which state 2 is never the current state."""
    n, nu, ns, size = 2, 3, 3, 80
    rng = np.random.default_rng(7)
    states = rng.integers(0, 2, size)
    actions = rng.integers(0, nu, (size, n))
    pi = uniform_policy(ns, n, nu)
    data = Dataset(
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
    return Problem(generate_mmdp(n, nu, ns, rng=8), data)


PROBLEMS = {
    # 27 joint actions per state and only 60 samples: most joint actions are never observed.
    "sparse": lambda: sampled_problem(3, 3, 3, 60, seed=0),
    # 9 joint actions per state, 3000 samples: every one is observed many times.
    "covered": lambda: sampled_problem(2, 3, 2, 3000, noise="gaussian", seed=10),
    "unvisited": unvisited_state_problem,
}


@pytest.fixture(scope="module", params=sorted(PROBLEMS))
def problem(request: pytest.FixtureRequest) -> Problem:
    return PROBLEMS[request.param]()


# ---------------------------------------------------------------------- brute force
def brute_force(
    d: Dataset, reward_fill: str | float, transition_fill: str
) -> tuple[list[np.ndarray], list[np.ndarray], dict[tuple[int, ...], int]]:
    """Dense R-hat(s), P-hat(s) and visit counts from a Python dict over the samples."""
    ns, n, nu = d.n_states, d.n_agents, d.n_actions
    rewards: dict[tuple[int, ...], list[float]] = defaultdict(list)
    nexts: dict[tuple[int, ...], list[int]] = defaultdict(list)
    for s, u, r, sn in zip(
        d.states.tolist(),
        d.actions.tolist(),
        d.rewards.tolist(),
        d.next_states.tolist(),
        strict=True,
    ):
        rewards[(s, *u)].append(r)
        nexts[(s, *u)].append(sn)
    r_dense, p_dense = [], []
    for s in range(ns):
        in_s = [r for k, v in rewards.items() if k[0] == s for r in v]
        next_s = [x for k, v in nexts.items() if k[0] == s for x in v]
        if isinstance(reward_fill, float):
            rf = reward_fill
        elif reward_fill == "mean" and in_s:
            rf = sum(in_s) / len(in_s)
        else:
            rf = 0.0
        if transition_fill == "uniform" or (transition_fill == "marginal" and not next_s):
            tf = np.full(ns, 1.0 / ns)
        elif transition_fill == "marginal":
            c = Counter(next_s)
            tf = np.array([c[x] / len(next_s) for x in range(ns)])
        else:
            tf = np.zeros(ns)
        r = np.full((nu,) * n, rf)
        p = np.broadcast_to(tf, (*(nu,) * n, ns)).copy()
        for key, vals in rewards.items():
            if key[0] == s:
                r[key[1:]] = sum(vals) / len(vals)
                c = Counter(nexts[key])
                p[key[1:]] = [c[x] / len(vals) for x in range(ns)]
        r_dense.append(r)
        p_dense.append(p)
    counts = {k: len(v) for k, v in rewards.items()}
    return r_dense, p_dense, counts


# ---------------------------------------------------------------------- fit_tabular
@pytest.mark.parametrize("reward_fill", REWARD_FILLS)
@pytest.mark.parametrize("transition_fill", TRANSITION_FILLS)
def test_fit_tabular_equals_brute_force(
    problem: Problem, reward_fill: str | float, transition_fill: str
) -> None:
    d = problem.data
    model = fit_tabular(d, reward_fill=reward_fill, transition_fill=transition_fill)
    r_ref, p_ref, counts = brute_force(d, reward_fill, transition_fill)
    assert isinstance(model, TabularModel)
    assert len(model.reward_tables) == len(model.transition_tables) == d.n_states
    for s in range(d.n_states):
        r_hat, p_hat = model.reward_tables[s], model.transition_tables[s]
        assert isinstance(r_hat, SparseTensor)
        assert r_hat.full_shape == r_ref[s].shape
        assert p_hat.full_shape == p_ref[s].shape
        # Sums in a different order: agree to rounding.
        np.testing.assert_allclose(r_hat.to_dense(), r_ref[s], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(p_hat.to_dense(), p_ref[s], rtol=1e-12, atol=1e-15)
        # Exactly the observed joint actions are stored, with their visit counts.
        keys = [(s, *u) for u in r_hat.coords.tolist()]
        assert sorted(keys) == sorted(k for k in counts if k[0] == s)
        np.testing.assert_array_equal(p_hat.coords, r_hat.coords)
        np.testing.assert_array_equal(model.counts[s], [counts[k] for k in keys])
        assert model.counts[s].dtype == np.int64
        # Observed rows are empirical distributions.
        if p_hat.nnz:
            np.testing.assert_allclose(p_hat.values.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(model.state_counts, np.bincount(d.states, minlength=d.n_states))
    np.testing.assert_array_equal(
        model.n_observed, [sum(1 for k in counts if k[0] == s) for s in range(d.n_states)]
    )


@pytest.mark.parametrize("transition_fill", TRANSITION_FILLS)
def test_transition_rows_are_distributions_unless_zero_filled(
    problem: Problem, transition_fill: str
) -> None:
    model = fit_tabular(problem.data, transition_fill=transition_fill)
    for s in range(problem.data.n_states):
        sums = model.transition_tables[s].to_dense().sum(axis=-1)
        if transition_fill == "zero":
            observed = np.zeros(sums.shape, bool)
            observed[tuple(model.transition_tables[s].coords.T)] = True
            np.testing.assert_allclose(sums[observed], 1.0, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(sums[~observed], 0.0)
        else:
            np.testing.assert_allclose(sums, 1.0, rtol=0, atol=1e-12)


def test_fit_tabular_without_dense_keys() -> None:
    # |U|^n = 10^20 joint actions: more than int64 linear indices can hold. A peaked policy
    # makes joint actions repeat, so the grouping is really exercised.
    m = generate_mmdp(20, 10, 2, rng=0)
    pi = np.full((2, 20, 10), 0.1 / 9)
    pi[:, :, 0] = 0.9
    d = sample_transitions(m, pi, 3000, rng=1)
    model = fit_tabular(d, reward_fill="mean")
    groups: dict[tuple[int, ...], list[int]] = defaultdict(list)
    for j, (s, u) in enumerate(zip(d.states.tolist(), d.actions.tolist(), strict=True)):
        groups[(s, *u)].append(j)
    assert max(len(v) for v in groups.values()) > 50
    assert int(model.n_observed.sum()) == len(groups)
    for s in range(2):
        r_hat, p_hat = model.reward_tables[s], model.transition_tables[s]
        keys = [(s, *u) for u in r_hat.coords.tolist()]
        assert sorted(keys) == sorted(k for k in groups if k[0] == s)
        np.testing.assert_array_equal(model.counts[s], [len(groups[k]) for k in keys])
        expect_r = [np.mean(d.rewards[groups[k]]) for k in keys]
        np.testing.assert_allclose(r_hat.evaluate(r_hat.coords), expect_r, rtol=1e-12)
        expect_p = [
            np.bincount(d.next_states[groups[k]], minlength=2) / len(groups[k]) for k in keys
        ]
        np.testing.assert_allclose(p_hat.evaluate(p_hat.coords), expect_p, rtol=1e-12)
        in_s = d.states == s
        unseen = np.ones((1, 20), np.int64) * 9  # almost surely never drawn (prob 1.2e-40)
        assert r_hat.evaluate(unseen)[0] == pytest.approx(d.rewards[in_s].mean(), rel=1e-12)


def test_fit_tabular_is_deterministic_and_read_only(problem: Problem) -> None:
    a = fit_tabular(problem.data)
    b = fit_tabular(problem.data)
    for s in range(problem.data.n_states):
        np.testing.assert_array_equal(a.reward_tables[s].values, b.reward_tables[s].values)
        np.testing.assert_array_equal(a.transition_tables[s].values, b.transition_tables[s].values)
        for arr in (
            a.reward_tables[s].values,
            a.transition_tables[s].coords,
            a.transition_tables[s].fill,
        ):
            assert not arr.flags.writeable


def test_fit_tabular_rejects_bad_input(problem: Problem) -> None:
    d = problem.data
    with pytest.raises(TypeError, match="'dataset' parameter of fit_tabular must be a Dataset"):
        fit_tabular({"states": d.states})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="'dataset'"):
        fit_tabular(None)  # type: ignore[arg-type]
    for bad in ("median", "", "Zero"):
        with pytest.raises(ValueError, match="'reward_fill' parameter of fit_tabular.*'zero'"):
            fit_tabular(d, reward_fill=bad)
    for bad_float in (math.nan, math.inf):
        with pytest.raises(ValueError, match="'reward_fill'.*finite"):
            fit_tabular(d, reward_fill=bad_float)
    with pytest.raises(TypeError, match="'reward_fill'"):
        fit_tabular(d, reward_fill=True)
    for bad in ("mean", "ones", 0.5, None):
        with pytest.raises(ValueError, match="'transition_fill' parameter.*'uniform'"):
            fit_tabular(d, transition_fill=bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- dense references
@dataclass(frozen=True)
class Estimate:
    rewards: list[Any]
    transitions: list[Any]


def dense_errors(m: MMDP, r_hat: list[np.ndarray], p_hat: list[np.ndarray]) -> dict[str, Any]:
    ns = m.n_states
    r_err, p_err, r_norm, p_norm = (np.empty(ns) for _ in range(4))
    slices = np.empty((ns, ns))
    for s in range(ns):
        r, p = to_dense(m.reward(s)), to_dense(m.transition(s))
        r_err[s] = np.linalg.norm(r_hat[s] - r)
        p_err[s] = np.linalg.norm(p_hat[s] - p)
        r_norm[s] = np.linalg.norm(r)
        p_norm[s] = np.linalg.norm(p)
        for sn in range(ns):
            slices[s, sn] = np.linalg.norm(p_hat[s][..., sn] - p[..., sn])
    return {
        "reward_error": np.linalg.norm(r_err),
        "reward_relative": np.linalg.norm(r_err) / np.linalg.norm(r_norm),
        "transition_error": np.linalg.norm(p_err),
        "transition_relative": np.linalg.norm(p_err) / np.linalg.norm(p_norm),
        "reward_errors": r_err,
        "transition_errors": p_err,
        "reward_norms": r_norm,
        "transition_norms": p_norm,
        "slice_errors": slices,
        "epsilon": max(r_err.max(), slices.max()),
    }


def assert_errors_match(errors: Any, ref: dict[str, Any], rtol: float = 1e-9) -> None:
    # atol only matters for errors that are (numerically) zero; 1e-12 is far below any
    # error a test here expects to be non-zero.
    for name, want in ref.items():
        np.testing.assert_allclose(getattr(errors, name), want, rtol=rtol, atol=1e-12, err_msg=name)
    assert errors.summary() == {
        k: getattr(errors, k)
        for k in ("reward_error", "reward_relative", "transition_error", "transition_relative")
    } | {"epsilon": errors.epsilon}


@pytest.mark.parametrize("reward_fill", REWARD_FILLS)
@pytest.mark.parametrize("transition_fill", TRANSITION_FILLS)
def test_model_errors_of_tabular_estimates_equal_dense_ones(
    problem: Problem, reward_fill: str | float, transition_fill: str
) -> None:
    m, d = problem.mmdp, problem.data
    model = fit_tabular(d, reward_fill=reward_fill, transition_fill=transition_fill)
    errors = model_errors(m, model)
    ref = dense_errors(
        m,
        [t.to_dense() for t in model.reward_tables],
        [t.to_dense() for t in model.transition_tables],
    )
    assert_errors_match(errors, ref)


@pytest.fixture(scope="module")
def cp_problem() -> MMDP:
    # Cyclic edges with k2 = 3: P(s) has 1 + |S| = 4 components, one gate per edge.
    return generate_mmdp(3, 3, 3, structure="independent", transition_rank=3, rng=4)


def test_model_errors_of_the_truth_are_zero(cp_problem: MMDP) -> None:
    m = cp_problem
    errors = model_errors(m, Estimate(m.rewards, m.transitions))
    # CP distances go through ||A||^2 + ||B||^2 - 2 <A, B>: an absolute accuracy of about
    # 1e-8 ||A|| (cp.distance's docstring); allow ten times that.
    assert np.all(errors.reward_errors <= 1e-7 * errors.reward_norms)
    assert np.all(errors.transition_errors <= 1e-7 * errors.transition_norms)
    assert np.all(errors.slice_errors <= 1e-7 * errors.transition_norms.max())
    assert errors.reward_relative <= 1e-7
    assert errors.transition_relative <= 1e-7
    assert errors.epsilon <= 1e-7 * errors.transition_norms.max()
    ref = dense_errors(m, [to_dense(r) for r in m.rewards], [to_dense(p) for p in m.transitions])
    np.testing.assert_allclose(errors.reward_norms, ref["reward_norms"], rtol=1e-12)
    np.testing.assert_allclose(errors.transition_norms, ref["transition_norms"], rtol=1e-12)


def perturbed(cp: CPTensor, rng: np.random.Generator, size: float) -> CPTensor:
    return CPTensor((cp.weights, [f + size * rng.standard_normal(f.shape) for f in cp.factors]))


def test_model_errors_of_perturbed_cp_estimates_equal_dense_ones(cp_problem: MMDP) -> None:
    m = cp_problem
    rng = np.random.default_rng(12)
    r_hat = [scale(r, 1.1) for r in m.rewards]
    p_hat = [perturbed(p, rng, 0.05) for p in m.transitions]
    errors = model_errors(m, Estimate(r_hat, p_hat))
    ref = dense_errors(m, [to_dense(r) for r in r_hat], [to_dense(p) for p in p_hat])
    assert_errors_match(errors, ref)
    np.testing.assert_allclose(errors.reward_errors, 0.1 * errors.reward_norms, rtol=1e-9)
    assert errors.reward_relative == pytest.approx(0.1, rel=1e-9)


def test_model_errors_of_mixed_cp_and_sparse_estimates(cp_problem: MMDP) -> None:
    m = cp_problem
    d = sample_transitions(m, uniform_policy(3, 3, 3), 400, rng=3)
    model = fit_tabular(d, transition_fill="marginal")
    rng = np.random.default_rng(13)
    r_hat = [perturbed(r, rng, 0.1) for r in m.rewards]
    errors = model_errors(m, Estimate(r_hat, list(model.transition_tables)))
    p_dense = [t.to_dense() for t in model.transition_tables]
    ref = dense_errors(m, [to_dense(r) for r in r_hat], p_dense)
    assert_errors_match(errors, ref)


def test_exact_sparse_estimate_with_full_coverage_has_zero_error(cp_problem: MMDP) -> None:
    # Every joint action stored with its true value: the error must vanish to rounding, not
    # to the sqrt(machine eps) ||R|| ~ 1e-8 ||R|| of a norm-expansion formula.
    m = cp_problem
    coords = np.stack(np.unravel_index(np.arange(27), (3, 3, 3)), axis=1)
    rewards, transitions = [], []
    for s in range(3):
        r, p = to_dense(m.reward(s)), to_dense(m.transition(s))
        rewards.append(SparseTensor((3, 3, 3), coords, r[tuple(coords.T)], np.array([0.7])))
        transitions.append(
            SparseTensor((3, 3, 3), coords, p[tuple(coords.T)], np.full(3, 0.2), trailing=True)
        )
    errors = model_errors(m, Estimate(rewards, transitions))
    assert errors.reward_relative < 1e-13
    assert errors.transition_relative < 1e-13
    assert errors.epsilon < 1e-13


def test_model_errors_rejects_bad_input(cp_problem: MMDP) -> None:
    m = cp_problem
    good = Estimate(m.rewards, m.transitions)
    with pytest.raises(TypeError, match="'mmdp' parameter of model_errors must be an MMDP"):
        model_errors("mmdp", good)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="'estimate' parameter"):
        model_errors(m, object())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"one reward and one transition tensor per state \(3\)"):
        model_errors(m, Estimate(m.rewards[:2], m.transitions))
    other = generate_mmdp(3, 4, 3, rng=0)  # |U| = 4 instead of 3
    wrong = fit_tabular(sample_transitions(other, uniform_policy(3, 3, 4), 50, rng=0))
    with pytest.raises(ValueError, match="shape"):
        model_errors(m, wrong)
    with pytest.raises(ValueError, match="shape"):
        model_errors(m, Estimate(other.rewards, other.transitions))


# ---------------------------------------------------------------------- consistency
def test_tabular_is_consistent_on_a_small_joint_space() -> None:
    # n = 2, |U| = 3, |S| = 2 under the uniform policy: 18 (s, u) pairs, each seen ~10^4
    # times in 2e5 samples, so every entry of P-hat has a standard error below 0.005.
    p = sampled_problem(2, 3, 2, 200_000, noise="none", seed=0, uniform=True)
    model = fit_tabular(p.data)
    assert np.all(model.n_observed == 9)
    assert min(c.min() for c in model.counts) > 5000
    errors = model_errors(p.mmdp, model)
    # Noise-free rewards averaged over identical values: exact up to summation rounding.
    assert errors.reward_relative < 1e-9
    assert errors.transition_relative < 0.02
    # Standardised errors of the 18 free entries P-hat(s)(u, 0) (|S| = 2): X^2 ~ chi^2_18,
    # which lies in [2, 60] with probability > 1 - 4e-6. A biased estimator (or a wrong
    # normalisation of the counts) lands far above.
    x2 = 0.0
    for s in range(2):
        coords = model.transition_tables[s].coords
        rows = p.mmdp.next_state_probs(np.full(coords.shape[0], s), coords)[:, 0]
        z = (model.transition_tables[s].values[:, 0] - rows) / np.sqrt(
            rows * (1 - rows) / model.counts[s]
        )
        x2 += float(z @ z)
    assert 2.0 < x2 < 60.0


def test_errors_decrease_with_more_samples() -> None:
    rel_r, rel_p = [], []
    for n_samples in (10**3, 10**4, 10**5):
        p = sampled_problem(2, 3, 2, n_samples, noise="bernoulli", seed=30, uniform=True)
        errors = model_errors(p.mmdp, fit_tabular(p.data))
        rel_r.append(errors.reward_relative)
        rel_p.append(errors.transition_relative)
    # Errors shrink like 1 / sqrt(N): a factor ~3.2 per decade. The squared errors are
    # chi^2-like with ~18 degrees of freedom, so a decade fails to shrink them by 0.9 with
    # probability ~1e-5 (F(18, 18) > 8) and two decades fail 0.3 with ~1e-6 (F > 11).
    for errs in (rel_r, rel_p):
        assert errs[1] < 0.9 * errs[0], errs
        assert errs[2] < 0.9 * errs[1], errs
        assert errs[2] < 0.3 * errs[0], errs
