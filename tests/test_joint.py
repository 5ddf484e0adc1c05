"""Tests of the joint (state-as-a-mode) estimator, its certified distributions and the choice
between per-state and joint fits (tesseract_mb.estimators.joint)."""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np
import pytest

from tesseract_mb.cp import CPTensor, random_cp, to_dense
from tesseract_mb.estimators.als import ConvergenceWarning
from tesseract_mb.estimators.distributions import complete_rows
from tesseract_mb.estimators.heldout import heldout_metrics, split_holdout
from tesseract_mb.estimators.joint import (
    STRUCTURE_CHOICES,
    JointDiagnostics,
    _combine,
    _per_transition,
    choose_structure,
    fibre_lower_bounds,
    fit_joint_model,
    lift_to_distribution,
    shrink_to_distribution,
)
from tesseract_mb.estimators.model import CPModel, InsufficientDataWarning, estimate_model
from tesseract_mb.mmdp import generate_mmdp
from tesseract_mb.policies import uniform_policy
from tesseract_mb.sampling import Dataset, sample_transitions
from tesseract_mb.theory import dense_model

ROW_TOL = 1e-12


def shared_data(
    n: int, u: int, ns: int, k: int, samples: int, seed: int, structure: str = "shared"
) -> tuple[Any, Dataset]:
    m = generate_mmdp(n, u, ns, transition_rank=k, structure=structure, rng=seed)
    return m, sample_transitions(m, uniform_policy(ns, n, u), samples, rng=seed + 1)


def quiet(fit: Any, *args: Any, **kwargs: Any) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InsufficientDataWarning)
        warnings.simplefilter("ignore", ConvergenceWarning)
        return fit(*args, **kwargs)


def signed_distribution_tensor(
    shape: tuple[int, ...], d: int, k: int, scale: float, seed: int
) -> CPTensor:
    """q_0 + scale * (zero-sum signed CP part): rows sum to one, some entries negative."""
    rng = np.random.default_rng(seed)
    q0 = rng.dirichlet(np.ones(d))
    acts = [np.hstack([np.ones((s, 1)), rng.standard_normal((s, k))]) for s in shape]
    c = rng.standard_normal((d, k))
    c -= c.mean(axis=0)
    last = np.hstack([q0[:, None], c])
    return CPTensor((np.concatenate([[1.0], np.full(k, scale)]), [*acts, last]))


# ---------------------------------------------------------------------- certified bounds
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("shape", [(3,), (4, 3), (2, 5, 3), (3, 3, 2, 2)])
def test_fibre_lower_bounds_exact_when_enumerated_and_conservative_otherwise(
    shape: tuple[int, ...], seed: int
) -> None:
    t = random_cp((*shape, 6), 3, rng=np.random.default_rng(seed))
    dense = to_dense(t)
    exact_min = dense.min(axis=tuple(range(len(shape))))
    b = fibre_lower_bounds(t)
    assert b.exact
    assert b.head_agents == tuple(range(len(shape)))
    np.testing.assert_allclose(b.lower, exact_min, rtol=0, atol=1e-12)
    for budget in (1, 6, 6 * shape[0]):
        loose = fibre_lower_bounds(t, max_entries=budget)
        assert np.all(loose.lower <= exact_min + 1e-12), (
            f"max_entries={budget}: bound {loose.lower} above the minimum {exact_min}"
        )
        assert loose.exact == (len(loose.head_agents) == len(shape))
    for j in range(len(shape)):
        per_action = np.moveaxis(dense, j, 0).reshape(shape[j], -1, 6).min(axis=1)
        kept = fibre_lower_bounds(t, keep=j)
        np.testing.assert_allclose(kept.lower, per_action, rtol=0, atol=1e-12)
        kept_loose = fibre_lower_bounds(t, keep=j, max_entries=1)
        assert np.all(kept_loose.lower <= per_action + 1e-12), f"keep={j}, max_entries=1"


# ---------------------------------------------------------------------- projections
@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("budget", [2**18, 8])
def test_shrink_makes_a_certified_distribution_with_the_same_components(
    seed: int, budget: int
) -> None:
    p = signed_distribution_tensor((4, 3, 5), 6, 2, 0.2, seed)
    before = to_dense(p)
    assert before.min() < 0, "the test needs negative entries"
    q, info = shrink_to_distribution(p, max_entries=budget)
    after = to_dense(q)
    assert q.weights.shape == p.weights.shape, "the projection must not add components"
    assert info.method == "shrink"
    assert 0 <= info.agent < 3
    assert after.min() >= 0.0, f"entry {after.min():.3g} < 0 after the shrink"
    assert info.certified_min >= 0.0
    assert info.certified_min <= after.min() + 1e-12, "the certificate must bound the entries"
    assert info.raw_lower <= before.min() + 1e-12
    np.testing.assert_allclose(after.sum(axis=-1), 1.0, rtol=0, atol=ROW_TOL)
    # Only agent j's actions whose slices went negative are touched, toward q_0.
    m = info.factors
    assert np.all((m > 0) & (m <= 1.0))
    moved = np.moveaxis(np.abs(after - before), info.agent, 0).reshape(m.size, -1).max(axis=1)
    np.testing.assert_array_equal(moved[m == 1.0], 0.0)
    if budget == 2**18:  # exact bounds: the smallest shrink factor is as large as it can be
        assert info.exact
        neg = np.moveaxis(before, info.agent, 0).reshape(m.size, -1).min(axis=1) < 0
        assert np.all(m[~neg] == 1.0)


def test_shrink_leaves_a_nonnegative_fit_alone_and_falls_back_to_the_lift() -> None:
    p = signed_distribution_tensor((3, 4), 5, 2, 1e-4, 0)
    assert to_dense(p).min() >= 0
    q, info = shrink_to_distribution(p)
    assert (info.method, info.agent) == ("none", -1)
    np.testing.assert_array_equal(to_dense(q), to_dense(p))
    # No positive intercept to shrink toward: the lift (mixture with the deficit).
    w = np.array([1.0, 0.3])
    a = np.array([[1.0, 1.0], [1.0, -1.0]])
    c = np.array([[0.0, 1.0], [1.0, -1.0]])  # q_0 = (0, 1) has a zero
    q, info = shrink_to_distribution(CPTensor((w, [a, c])))
    dense = to_dense(q)
    assert info.method == "lift"
    assert dense.min() >= -1e-15
    assert info.certified_min >= -1e-15
    np.testing.assert_allclose(dense.sum(axis=1), 1.0, rtol=0, atol=ROW_TOL)


@pytest.mark.parametrize("seed", range(3))
def test_complete_rows_sums_to_one_and_keeps_rows_that_already_did(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = random_cp((3, 4, 5), 3, rng=rng)  # signed, rows summing to anything
    q0 = rng.random(5) + 0.1
    done = complete_rows(p, q0)
    dense, before = to_dense(done), to_dense(p)
    np.testing.assert_allclose(dense.sum(axis=-1), 1.0, rtol=0, atol=ROW_TOL)
    # The dense reference: P + q (1 - row sums).
    want = before + (q0 / q0.sum()) * (1.0 - before.sum(axis=-1, keepdims=True))
    np.testing.assert_allclose(dense, want, rtol=0, atol=1e-12)
    assert done.weights.shape[0] == p.weights.shape[0] + 1  # the intercept, no more
    # A tensor whose rows already sum to one is unchanged, and the shrink then certifies it.
    ok = signed_distribution_tensor((3, 4), 5, 2, 0.2, seed)
    np.testing.assert_allclose(to_dense(complete_rows(ok, q0)), to_dense(ok), atol=1e-12)
    fixed, _ = shrink_to_distribution(done)
    assert to_dense(fixed).min() >= 0.0
    np.testing.assert_allclose(to_dense(fixed).sum(axis=-1), 1.0, rtol=0, atol=ROW_TOL)
    with pytest.raises(ValueError, match="'default' parameter of complete_rows"):
        complete_rows(p, np.zeros(5))
    with pytest.raises(ValueError, match="'default' parameter of complete_rows"):
        complete_rows(p, np.ones(4))


def test_rtpm_estimates_are_distributions_unless_asked_for_the_slices() -> None:
    m = generate_mmdp(4, 4, 2, rng=0)
    data = sample_transitions(m, uniform_policy(2, 4, 4), 3000, rng=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InsufficientDataWarning)
        est = estimate_model(data, reward_rank=2, transition_rank=2, method="rtpm", rng=2)
        raw = estimate_model(
            data, reward_rank=2, transition_rank=2, method="rtpm", project=False, rng=2
        )
    _, truth = dense_model(m)
    for s in range(m.n_states):
        p, p_raw = to_dense(est.transitions[s]), to_dense(raw.transitions[s])
        assert p.min() >= 0.0
        np.testing.assert_allclose(p.sum(axis=-1), 1.0, rtol=0, atol=ROW_TOL)
        assert abs(p_raw.sum(axis=-1) - 1.0).max() > 1e-3, "RTPM's slices do not sum to one"
        # Completing and shrinking does not cost accuracy against the truth.
        err = np.linalg.norm(p - truth[s])
        assert err <= 1.05 * np.linalg.norm(p_raw - truth[s]) + 1e-12
    assert est.diagnostics.row_sum_rms.max() < 1e-9
    assert raw.diagnostics.row_sum_rms.max() > 1e-6


@pytest.mark.parametrize("seed", range(3))
def test_lift_is_the_smallest_mixture_that_is_nonnegative(seed: int) -> None:
    p = signed_distribution_tensor((3, 4), 5, 2, 0.2, seed)
    before = to_dense(p)
    lifted, deficit, bounds = lift_to_distribution(p)
    after = to_dense(lifted)
    assert lifted.weights.shape == p.weights.shape  # folded into the intercept
    np.testing.assert_allclose(deficit, np.maximum(-before.min(axis=(0, 1)), 0), atol=1e-12)
    lam = deficit.sum() / (1 + deficit.sum())
    mixture = (1 - lam) * before + lam * deficit / deficit.sum()
    np.testing.assert_allclose(after, mixture, rtol=1e-12, atol=1e-15)
    assert after.min() >= -1e-15
    # Exact bounds: the worst entry of every column with a deficit lands on zero.
    assert np.all(np.abs(after.min(axis=(0, 1))[deficit > 0]) <= 1e-12)
    np.testing.assert_allclose(after.sum(axis=-1), 1.0, rtol=0, atol=ROW_TOL)
    assert bounds.exact


# ---------------------------------------------------------------------- the joint fit
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_joint_fit_recovers_shared_structure_far_better_than_per_state(seed: int) -> None:
    n, u, ns, k = 2, 4, 12, 3
    m, data = shared_data(n, u, ns, k, 20_000, seed)
    truth = dense_model(m)[1]
    joint = quiet(fit_joint_model, data, reward_rank=2, transition_rank=k, rng=seed)
    per = quiet(estimate_model, data, reward_rank=2, transition_rank=k, rng=seed)
    pj, pp = dense_model(joint)[1], dense_model(per)[1]
    const = truth.mean(axis=tuple(range(truth.ndim - 1)))  # the best state-free constant

    def rel(p: np.ndarray) -> float:
        return float(np.linalg.norm(p - truth) / np.linalg.norm(truth))

    label = f"seed={seed}: joint {rel(pj):.3g}, per-state {rel(pp):.3g}, constant {rel(const):.3g}"
    assert rel(pj) < 0.1, label
    assert rel(pj) < 0.7 * rel(pp), label
    assert rel(pj) < 0.8 * rel(const + 0 * truth), label
    assert pj.min() >= 0.0, f"seed={seed}: negative entry {pj.min():.3g}"
    np.testing.assert_allclose(pj.sum(axis=-1), 1.0, rtol=0, atol=ROW_TOL)
    diag = joint.diagnostics
    assert isinstance(diag, JointDiagnostics)
    assert diag.certified_min.min() >= 0.0
    assert diag.bound_exact.all()
    assert diag.certified_min.min() <= pj.min() + 1e-12
    assert joint.method == "als-joint"
    assert (joint.reward_rank, joint.transition_rank) == (2, k)
    # Sliced from one tensor: at most k components per state (fewer if the ridge path chose
    # the constant), the same action factors everywhere (the projection may rescale one
    # agent's rows in a state, never the others').
    for s in range(ns):
        p_s = joint.transitions[s]
        assert p_s.weights.shape == joint.transitions[0].weights.shape
        assert p_s.weights.shape[0] <= k
        assert joint.rewards[s].weights.shape[0] <= 2
        shared = [i for i in range(n) if i != diag.shrink_agent[s]]
        for i in shared:
            np.testing.assert_array_equal(p_s.factors[i], joint.transitions[0].factors[i])
    # More samples: the error keeps falling (a consistent estimator, not a lucky constant).
    _, more = shared_data(n, u, ns, k, 100_000, seed)
    pj_more = dense_model(quiet(fit_joint_model, more, reward_rank=2, transition_rank=k, rng=seed))
    assert rel(pj_more[1]) < 0.6 * rel(pj), f"{label}; at 10^5 samples {rel(pj_more[1]):.3g}"


def test_joint_fit_is_seeded_and_diagnostics_summarise() -> None:
    _, data = shared_data(2, 3, 5, 3, 3000, 4)
    a = quiet(fit_joint_model, data, reward_rank=2, transition_rank=3, rng=7)
    b = quiet(fit_joint_model, data, reward_rank=2, transition_rank=3, rng=np.random.default_rng(7))
    for x, y in zip((*a.rewards, *a.transitions), (*b.rewards, *b.transitions), strict=True):
        np.testing.assert_array_equal(x.weights, y.weights)
        for f, g in zip(x.factors, y.factors, strict=True):
            np.testing.assert_array_equal(f, g)
    summary = a.diagnostics.summary()
    assert summary["transition_structure"] == "joint"
    assert summary["certified_min"] >= 0.0
    assert summary["max_row_sum_rms"] < 1e-12
    raw = quiet(fit_joint_model, data, reward_rank=2, transition_rank=3, project=False, rng=7)
    np.testing.assert_array_equal(raw.diagnostics.raw_lower_bound, a.diagnostics.raw_lower_bound)
    np.testing.assert_allclose(dense_model(raw)[1].sum(axis=-1), 1.0, rtol=0, atol=ROW_TOL)


def test_joint_fit_falls_back_for_unvisited_states_and_scarce_data() -> None:
    m, data = shared_data(2, 3, 4, 2, 2000, 5)
    data = data.subset(data.states != 2)
    with pytest.warns(InsufficientDataWarning, match=r"States \[2\] were never visited"):
        est = quiet_convergence(fit_joint_model, data, reward_rank=2, transition_rank=2, rng=0)
    assert 2 in est.diagnostics.unvisited
    assert 2 in est.diagnostics.fallback_states
    freq = np.bincount(data.next_states, minlength=4) / data.n_samples
    np.testing.assert_allclose(dense_model(est)[1][2], np.broadcast_to(freq, (3, 3, 4)))
    np.testing.assert_allclose(dense_model(est)[0][2], data.rewards.mean())
    # Fewer distinct (s, u) than the degrees of freedom: the rank is reduced, with a warning.
    few = sample_transitions(m, uniform_policy(4, 2, 3), 12, rng=0)
    with pytest.warns(InsufficientDataWarning, match="degrees of freedom"):
        est = quiet_convergence(fit_joint_model, few, reward_rank=3, transition_rank=3, rng=0)
    assert dense_model(est)[1].min() >= 0.0


def quiet_convergence(fit: Any, *args: Any, **kwargs: Any) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return fit(*args, **kwargs)


def test_joint_fit_never_densifies_a_large_joint_space() -> None:
    n, u, ns, k = 10, 10, 4, 3  # 10^10 joint actions per state
    m = generate_mmdp(n, u, ns, transition_rank=k, structure="shared", rng=0)
    data = sample_transitions(m, uniform_policy(ns, n, u), 3000, rng=1)
    start = time.perf_counter()
    est = quiet(fit_joint_model, data, reward_rank=2, transition_rank=k, rng=2)
    seconds = time.perf_counter() - start
    assert seconds < 20, f"{seconds:.1f} s for 3000 samples: something scales with |U|^n"
    diag = est.diagnostics
    assert not diag.bound_exact.any(), "10^10 joint actions cannot have been enumerated"
    assert diag.certified_min.min() >= 0.0
    probe = np.random.default_rng(3).integers(0, u, size=(20_000, n))
    for s in range(ns):
        p = est.next_state_probs(np.full(probe.shape[0], s), probe)
        assert p.min() >= diag.certified_min[s] - 1e-12
        np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=0, atol=ROW_TOL)


# ---------------------------------------------------------------------- choosing
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(("structure", "expected"), [("shared", "joint"), ("mixture", "per-state")])
def test_choose_structure_picks_joint_on_shared_data_and_per_state_otherwise(
    structure: str, expected: str, seed: int
) -> None:
    _, data = shared_data(2, 4, 8, 3, 10_000, seed, structure=structure)
    choice = choose_structure(data, reward_rank=2, transition_rank=3, refit=False, rng=seed)
    t = choice.transitions
    label = f"{structure} seed={seed}: joint - per-state loglik {t.joint_minus_per_state:.4f}"
    assert choice.transition_structure == expected, f"{label} +- {t.standard_error:.4f}"
    assert t.simpler == "joint"
    assert choice.model is None
    assert (choice.n_train, choice.n_test) == (8000, 2000)
    # The scores are heldout_metrics' own, and the paired differences agree with them.
    per, joint = choice.score("per-state"), choice.score("joint")
    assert math.isclose(
        joint.next_state_loglik - per.next_state_loglik, t.joint_minus_per_state, abs_tol=1e-9
    )
    mse = (joint.reward_rmse**2) - (per.reward_rmse**2)
    assert math.isclose(mse, choice.rewards.joint_minus_per_state, abs_tol=1e-9)
    # Never a loss beyond the noise of the comparison.
    chosen = choice.score(choice.transition_structure)
    best = max(per.next_state_loglik, joint.next_state_loglik)
    assert chosen.next_state_loglik >= best - t.standard_error


def test_choose_structure_refits_the_winner_on_all_data() -> None:
    _, data = shared_data(2, 3, 6, 3, 4000, 3)
    choice = choose_structure(data, reward_rank=2, transition_rank=3, gamma=0.9, rng=1)
    model = choice.model
    assert isinstance(model, CPModel)
    assert model.gamma == 0.9
    assert choice.refit_seconds > 0
    assert choice.structure in (*STRUCTURE_CHOICES, "mixed")
    summary = choice.summary()
    assert summary["transition_structure"] == choice.transition_structure
    assert [s["method"] for s in summary["scores"]] == ["per-state", "joint"]


def test_mixed_model_takes_rewards_from_one_fit_and_transitions_from_the_other() -> None:
    _, data = shared_data(2, 3, 4, 2, 2000, 6)
    per = quiet(estimate_model, data, reward_rank=2, transition_rank=2, rng=0)
    joint = quiet(fit_joint_model, data, reward_rank=2, transition_rank=2, rng=0)
    mixed = _combine(per, joint, "per-state")
    assert mixed.method == "als-mixed"
    assert mixed.rewards is per.rewards
    assert mixed.transitions is joint.transitions
    diag = mixed.diagnostics
    assert isinstance(diag, JointDiagnostics)
    assert (diag.reward_structure, diag.transition_structure) == ("per-state", "joint")
    np.testing.assert_array_equal(diag.reward_ridges, per.diagnostics.reward_ridges)
    other = _combine(joint, per, "joint")
    assert other.diagnostics.transition_structure == "per-state"
    assert np.isnan(other.diagnostics.certified_min).all()


def test_per_transition_scores_match_heldout_metrics() -> None:
    _, data = shared_data(2, 3, 4, 2, 2000, 8)
    train, test = split_holdout(data, 0.25, rng=0)
    model = quiet(estimate_model, train, reward_rank=2, transition_rank=2, rng=0)
    ll, sq = _per_transition(model, test)
    ref = heldout_metrics(model, test)
    assert math.isclose(float(ll.mean()), ref.next_state_loglik, rel_tol=1e-12)
    assert math.isclose(float(np.sqrt(sq.mean())), ref.reward_rmse, rel_tol=1e-12)


# ---------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def small() -> Dataset:
    return shared_data(2, 3, 3, 2, 500, 9)[1]


BAD_FIT = [
    ({"reward_rank": 0}, ValueError, r"'reward_rank' parameter of fit_joint_model.*\[1, inf\)"),
    ({"transition_rank": 1.5}, TypeError, "'transition_rank'"),
    ({"holdout": 0.7}, ValueError, r"'holdout'.*\(0.0, 0.5\]"),
    ({"gamma": 1.0}, ValueError, "'gamma'"),
    ({"project": "yes"}, TypeError, "'project'"),
    ({"rng": -1}, TypeError, "'rng'"),
]


@pytest.mark.parametrize(("overrides", "exc", "pattern"), BAD_FIT)
def test_fit_joint_model_rejects_bad_input(
    small: Dataset, overrides: dict[str, Any], exc: type, pattern: str
) -> None:
    kw: dict[str, Any] = {"reward_rank": 1, "transition_rank": 2, "rng": 0, **overrides}
    with pytest.raises(exc, match=pattern):
        fit_joint_model(small, **kw)


BAD_CHOOSE = [
    ({"transition_rank": 0}, ValueError, r"'transition_rank' parameter of choose_structure"),
    ({"joint_reward_rank": 0}, ValueError, "'joint_reward_rank'"),
    ({"joint_transition_rank": "2"}, TypeError, "'joint_transition_rank'"),
    ({"test_fraction": 1.0}, ValueError, r"'test_fraction'.*\(0.0, 1.0\)"),
    ({"refit": 1}, TypeError, "'refit'"),
]


@pytest.mark.parametrize(("overrides", "exc", "pattern"), BAD_CHOOSE)
def test_choose_structure_rejects_bad_input(
    small: Dataset, overrides: dict[str, Any], exc: type, pattern: str
) -> None:
    kw: dict[str, Any] = {"reward_rank": 1, "transition_rank": 2, "rng": 0, **overrides}
    with pytest.raises(exc, match=pattern):
        choose_structure(small, **kw)


def test_datasets_and_tensors_are_checked(small: Dataset) -> None:
    with pytest.raises(TypeError, match="'dataset' parameter of fit_joint_model"):
        fit_joint_model("data.csv", reward_rank=1, transition_rank=1)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="'dataset' parameter of choose_structure"):
        choose_structure(None, reward_rank=1, transition_rank=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="holds no samples"):
        fit_joint_model(
            small.subset(np.zeros(small.n_samples, bool)), reward_rank=1, transition_rank=1
        )
    t = random_cp((3, 4), 2, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="'keep' parameter of fibre_lower_bounds"):
        fibre_lower_bounds(t, keep=1)  # one agent: only keep=0 exists
    with pytest.raises(ValueError, match="'max_entries'"):
        fibre_lower_bounds(t, max_entries=0)
    with pytest.raises(ValueError, match="order >= 2"):
        shrink_to_distribution(random_cp((3,), 1, rng=np.random.default_rng(0)))
