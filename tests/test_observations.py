"""Grouping samples by (state, joint action) and the importance-weighted moment tensors.

``group_observations`` is checked against a Python dict over the samples; the moment tensors
built from its IPW sums are checked to be unbiased estimates of R(s) and P(s, s') by
averaging them over many independent datasets (dense references: the problem is tiny).
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import numpy as np
import pytest

from tesseract_mb import (
    Dataset,
    generate_mmdp,
    joint_probability,
    random_policy,
    sample_transitions,
    uniform_policy,
)
from tesseract_mb.cp import to_dense
from tesseract_mb.estimators.observations import (
    Observations,
    StateObservations,
    group_observations,
)
from tesseract_mb.estimators.registry import fit_model, get_estimator


# ---------------------------------------------------------------------- datasets
def sampled(n: int, nu: int, ns: int, size: int, seed: int, **kw: Any) -> Dataset:
    m = generate_mmdp(n, nu, ns, rng=seed)
    pi = random_policy(ns, n, nu, delta=0.05, rng=seed + 1)
    return sample_transitions(m, pi, size, rng=seed + 2, **kw)


def hand_built(n: int, nu: int, ns: int, size: int, seed: int, visited: int) -> Dataset:
    """Uniform-ish random columns in which only states < ``visited`` are ever current."""
    rng = np.random.default_rng(seed)
    states = rng.integers(0, visited, size)
    # Few distinct actions per agent so that joint actions repeat even for large n.
    actions = rng.integers(0, min(nu, 2), (size, n))
    pi = random_policy(ns, n, nu, delta=0.2 / nu, rng=seed + 1)
    return Dataset(
        states=states,
        actions=actions,
        rewards=rng.normal(size=size),
        next_states=rng.integers(0, ns, size),
        behaviour_prob=joint_probability(pi, states, actions),
        policies=pi[None],
        policy_index=np.zeros(size, np.int64),
        chain=np.zeros(size, np.int64),
        n_states=ns,
        n_actions=nu,
    )


def two_policy_dataset() -> Dataset:
    """Two episodes under different behaviour policies (per-sample pi(u|s) differs)."""
    m = generate_mmdp(2, 3, 3, rng=3)
    a = sample_transitions(m, random_policy(3, 2, 3, delta=0.1, rng=4), 150, rng=5)
    b = sample_transitions(m, random_policy(3, 2, 3, delta=0.1, rng=6), 150, rng=7)
    return a.concatenate(b)


DATASETS = {
    "sampled-n2": lambda: sampled(2, 3, 3, 200, seed=0),
    "sampled-n3-sparse": lambda: sampled(3, 4, 2, 60, seed=10, reward_noise="gaussian"),
    "two-policies": two_policy_dataset,
    "unvisited-state": lambda: hand_built(2, 3, 4, 90, seed=20, visited=3),
    # 10^20 joint actions: row keys are byte strings instead of int64 linear indices.
    "big-keys": lambda: hand_built(20, 10, 3, 400, seed=30, visited=2),
}


@pytest.fixture(scope="module", params=sorted(DATASETS))
def dataset(request: pytest.FixtureRequest) -> Dataset:
    return DATASETS[request.param]()


def brute_force(d: Dataset) -> dict[tuple[int, ...], dict[str, Any]]:
    """Per-(s, u) sums by a Python loop over the samples."""
    out: dict[tuple[int, ...], dict[str, Any]] = defaultdict(
        lambda: {
            "count": 0,
            "r": 0.0,
            "r2": 0.0,
            "next": np.zeros(d.n_states, np.int64),
            "inv_p": 0.0,
            "r_ipw": 0.0,
            "next_ipw": np.zeros(d.n_states),
        }
    )
    for s, u, r, sn, p in zip(
        d.states.tolist(),
        d.actions.tolist(),
        d.rewards.tolist(),
        d.next_states.tolist(),
        d.behaviour_prob.tolist(),
        strict=True,
    ):
        e = out[(s, *u)]
        e["count"] += 1
        e["r"] += r
        e["r2"] += r * r
        e["next"][sn] += 1
        e["inv_p"] += 1.0 / p
        e["r_ipw"] += r / p
        e["next_ipw"][sn] += 1.0 / p
    return dict(out)


# ---------------------------------------------------------------------- group_observations
def test_group_observations_equals_brute_force(dataset: Dataset) -> None:
    obs = group_observations(dataset)
    ref = brute_force(dataset)
    assert isinstance(obs, Observations)
    assert (obs.n_states, obs.n_agents, obs.n_actions) == (
        dataset.n_states,
        dataset.n_agents,
        dataset.n_actions,
    )
    assert len(obs) == dataset.n_states
    assert obs.shape == (dataset.n_actions,) * dataset.n_agents
    for s in range(dataset.n_states):
        o = obs[s]
        assert isinstance(o, StateObservations)
        assert o.state == s
        assert o.shape == obs.shape
        keys = [(s, *u) for u in o.coords.tolist()]
        want = sorted(k for k in ref if k[0] == s)
        assert sorted(keys) == want, f"state {s}: wrong set of observed joint actions"
        assert len(set(keys)) == len(keys), f"state {s}: duplicated joint actions"
        assert o.n_distinct == len(want)
        e = [ref[k] for k in keys]
        np.testing.assert_array_equal(o.counts, [x["count"] for x in e])
        # Sums in a different order: equal to rounding.
        tol = {"rtol": 1e-12, "atol": 1e-12}
        np.testing.assert_allclose(o.reward_sum, [x["r"] for x in e], **tol)
        np.testing.assert_allclose(o.reward_sq_sum, [x["r2"] for x in e], **tol)
        np.testing.assert_allclose(o.inv_prob_sum, [x["inv_p"] for x in e], **tol)
        np.testing.assert_allclose(o.reward_ipw_sum, [x["r_ipw"] for x in e], **tol)
        np.testing.assert_array_equal(
            o.next_counts, np.array([x["next"] for x in e]).reshape(-1, dataset.n_states)
        )
        np.testing.assert_allclose(
            o.next_ipw_sum,
            np.array([x["next_ipw"] for x in e]).reshape(-1, dataset.n_states),
            **tol,
        )
        assert o.n_samples == sum(x["count"] for x in e) == int(np.sum(dataset.states == s))
        if o.n_distinct:
            np.testing.assert_allclose(o.reward_mean, o.reward_sum / o.counts, rtol=1e-15)
            np.testing.assert_allclose(o.next_freq.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(obs.state_counts, dataset.state_counts())
    assert obs.state_counts.sum() == dataset.n_samples


def test_dtypes(dataset: Dataset) -> None:
    for o in group_observations(dataset).states:
        assert o.coords.dtype == np.int64
        assert o.counts.dtype == o.next_counts.dtype == np.int64
        for name in ("reward_sum", "reward_sq_sum", "inv_prob_sum", "reward_ipw_sum"):
            assert getattr(o, name).dtype == np.float64, name
        assert o.next_ipw_sum.dtype == np.float64


def test_coords_sorted_lexicographically(dataset: Dataset) -> None:
    for o in group_observations(dataset).states:
        rows = [tuple(r) for r in o.coords.tolist()]
        assert rows == sorted(rows), f"state {o.state}: coords not in lexicographic order"
        assert all(a < b for a, b in zip(rows, rows[1:], strict=False)), "not strictly sorted"


@pytest.mark.parametrize("name", ["unvisited-state", "big-keys"])
def test_unvisited_states_give_empty_arrays(name: str) -> None:
    d = DATASETS[name]()
    obs = group_observations(d)
    unvisited = [s for s in range(d.n_states) if not np.any(d.states == s)]
    assert unvisited, "the fixture must leave a state unvisited"
    n, ns = d.n_agents, d.n_states
    for s in unvisited:
        o = obs[s]
        assert o.n_samples == 0
        assert o.n_distinct == 0
        assert o.coords.shape == (0, n)
        for name_ in ("counts", "reward_sum", "reward_sq_sum", "inv_prob_sum", "reward_ipw_sum"):
            assert getattr(o, name_).shape == (0,), name_
        assert o.next_counts.shape == o.next_ipw_sum.shape == (0, ns)
        assert o.reward_mean.shape == (0,)
        assert o.next_freq.shape == (0, ns)


def test_empty_dataset_gives_empty_states() -> None:
    pi = uniform_policy(2, 3, 4)
    empty = np.zeros(0, np.int64)
    d = Dataset(
        states=empty,
        actions=np.zeros((0, 3), np.int64),
        rewards=np.zeros(0),
        next_states=empty,
        behaviour_prob=np.zeros(0),
        policies=pi[None],
        policy_index=empty,
        chain=empty,
        n_states=2,
        n_actions=4,
    )
    obs = group_observations(d)
    assert len(obs) == 2
    np.testing.assert_array_equal(obs.state_counts, [0, 0])
    for o in obs.states:
        assert o.coords.shape == (0, 3)
        assert o.next_counts.shape == (0, 2)
        assert o.reward_sum.dtype == np.float64, "float sums even without samples"


@pytest.mark.parametrize("bad", [None, {"states": [0]}, np.zeros((3, 4))])
def test_group_observations_rejects_non_datasets(bad: Any) -> None:
    with pytest.raises(TypeError, match="'dataset' parameter must be a Dataset"):
        group_observations(bad)


# ---------------------------------------------------------------------- moment tensors
N_SEEDS = 200


def moment_tensors(o: StateObservations, ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense IPW moments of one state: (1/N_s) sum y / pi at each observed u, zero elsewhere."""
    r = np.zeros(o.shape)
    p = np.zeros((*o.shape, ns))
    if o.n_samples:
        r[tuple(o.coords.T)] = o.reward_ipw_sum / o.n_samples
        p[tuple(o.coords.T)] = o.next_ipw_sum / o.n_samples
    return r, p


@pytest.fixture(scope="module")
def moment_experiment() -> dict[str, Any]:
    """Moment tensors of 200 independent datasets of one small problem (n=2, |U|=3, |S|=2).

    One recorded step per chain (n_chains = N): the samples are independent, and given the
    states the joint actions are independent draws from pi(.|s), so (1/N_s) sum_t y_t e_u /
    pi(u|s) is exactly unbiased for R(s) (given N_s > 0; with N = 400 a state is never empty).
    """
    n, nu, ns, size = 2, 3, 2, 400
    m = generate_mmdp(n, nu, ns, rng=0)
    pi = random_policy(ns, n, nu, delta=0.05, concentration=1.0, rng=1)
    assert pi.max() - pi.min() > 0.3, "the policy must be far from uniform"
    moments_r = np.zeros((N_SEEDS, ns, *(nu,) * n))
    moments_p = np.zeros((N_SEEDS, ns, *(nu,) * n, ns))
    plain_r = np.zeros_like(moments_r)
    for seed in range(N_SEEDS):
        d = sample_transitions(m, pi, size, n_chains=size, burn_in=5, rng=1000 + seed)
        obs = group_observations(d)
        for s in range(ns):
            moments_r[seed, s], moments_p[seed, s] = moment_tensors(obs[s], ns)
            o = obs[s]
            plain_r[seed, s][tuple(o.coords.T)] = o.reward_sum / max(o.n_samples, 1)
    return {
        "mmdp": m,
        "r": moments_r,
        "p": moments_p,
        "plain_r": plain_r,
        "true_r": np.stack([to_dense(m.reward(s)) for s in range(ns)]),
        "true_p": np.stack([to_dense(m.transition(s)) for s in range(ns)]),
    }


def z_scores(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    mean = samples.mean(axis=0)
    se = samples.std(axis=0, ddof=1) / math.sqrt(samples.shape[0])
    return np.abs(mean - truth) / np.maximum(se, 1e-12)


def test_reward_moment_is_unbiased(moment_experiment: dict[str, Any]) -> None:
    z = z_scores(moment_experiment["r"], moment_experiment["true_r"])
    # 18 entries; |z| > 4.5 has probability ~7e-6 each for an unbiased estimator.
    assert z.max() < 4.5, f"IPW reward moment biased: max z-score {z.max():.2f}\n{z}"


def test_transition_moment_is_unbiased(moment_experiment: dict[str, Any]) -> None:
    z = z_scores(moment_experiment["p"], moment_experiment["true_p"])
    assert z.max() < 4.5, f"IPW transition moment biased: max z-score {z.max():.2f}\n{z}"


def test_moment_test_has_power(moment_experiment: dict[str, Any]) -> None:
    """Without the 1/pi weights (the empirical mean times pi(u)) the same check must fail."""
    z = z_scores(moment_experiment["plain_r"], moment_experiment["true_r"])
    assert z.max() > 20, f"the unbiasedness check cannot tell IPW from plain means: {z.max()}"


# ---------------------------------------------------------------------- chunked grouping
def _same_grouping(a: Observations, b: Observations) -> None:
    """Equal groupings, float sums included: they are exact sums rounded once."""
    assert (a.n_states, a.shape) == (b.n_states, b.shape)
    for sa, sb in zip(a.states, b.states, strict=True):
        np.testing.assert_array_equal(sa.coords, sb.coords)
        np.testing.assert_array_equal(sa.counts, sb.counts)
        np.testing.assert_array_equal(sa.next_counts, sb.next_counts)
        assert sa.counts.dtype == sb.counts.dtype == np.int64
        for field in ("reward_sum", "reward_sq_sum", "inv_prob_sum", "reward_ipw_sum"):
            np.testing.assert_array_equal(getattr(sa, field), getattr(sb, field))
        np.testing.assert_array_equal(sa.next_ipw_sum, sb.next_ipw_sum)


@pytest.mark.parametrize("name", sorted(DATASETS))
@pytest.mark.parametrize("n_chunks", [1, 2, 7, 33])
@pytest.mark.parametrize("tables", ["by column", "flat"])
def test_chunked_grouping_equals_the_grouping_of_all_rows(
    name: str, n_chunks: int, tables: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tesseract_mb.estimators import observations
    from tesseract_mb.estimators.observations import group_observations_chunked

    if tables == "flat":  # the merges' one-call path for the next-state tables of many states
        monkeypatch.setattr(observations, "_FEW_COLUMNS", 0)

    data = DATASETS[name]()
    whole = group_observations(data)
    cuts = np.sort(np.random.default_rng(n_chunks).integers(0, data.n_samples, n_chunks - 1))
    pieces = [data.subset(ix) for ix in np.split(np.arange(data.n_samples), cuts)]
    chunked = group_observations_chunked(iter(pieces))
    _same_grouping(chunked, whole)
    if n_chunks == 1:
        for sa, sb in zip(chunked.states, whole.states, strict=True):  # the same sums
            np.testing.assert_array_equal(sa.reward_sum, sb.reward_sum)


def test_merge_is_order_free_and_keeps_unknown_behaviour_probabilities() -> None:
    from tesseract_mb.estimators.observations import merge_observations

    data = sampled(3, 4, 3, 600, seed=4)
    rng = np.random.default_rng(0)
    part_of = rng.integers(0, 3, data.n_samples)  # a random (not contiguous) partition
    parts = [group_observations(data.subset(part_of == i)) for i in range(3)]
    whole = group_observations(data)
    _same_grouping(merge_observations(parts), whole)
    _same_grouping(merge_observations(parts[::-1]), whole)
    nested = merge_observations([merge_observations(parts[:2]), parts[2]])
    _same_grouping(nested, whole)
    # Logged data without behaviour probabilities: the importance-weighted sums stay NaN.
    logged = Dataset.from_arrays(
        states=data.states,
        actions=data.actions,
        rewards=data.rewards,
        next_states=data.next_states,
        n_states=data.n_states,
        n_actions=data.n_actions,
    )
    halves = [group_observations(logged.subset(part_of == i)) for i in range(3)]
    merged = merge_observations(halves)
    for s in merged.states:
        assert np.all(np.isnan(s.inv_prob_sum))
        np.testing.assert_array_equal(s.counts, group_observations(logged).states[s.state].counts)


@pytest.mark.parametrize("n_chunks", [1, 5])
def test_grouping_without_ipw_sums_keeps_the_rest(n_chunks: int) -> None:
    """ipw=False leaves out the importance-weighted sums only: every other field equals the
    full grouping's, chunked or not; a merge with a part lacking them lacks them; and the
    moment methods refuse such a grouping by name."""
    from tesseract_mb.estimators.observations import (
        group_observations_chunked,
        merge_observations,
    )
    from tesseract_mb.estimators.rtpm import moment_entries

    data = sampled(3, 4, 3, 900, seed=6)
    full = group_observations(data)
    pieces = [data.subset(ix) for ix in np.array_split(np.arange(data.n_samples), n_chunks)]
    lean = group_observations_chunked(iter(pieces), ipw=False)
    assert (full.has_ipw, full.has_behaviour_prob) == (True, True)
    assert (lean.has_ipw, lean.has_behaviour_prob) == (False, False)
    for sa, sb in zip(lean.states, full.states, strict=True):
        assert (sa.inv_prob_sum, sa.reward_ipw_sum, sa.next_ipw_sum) == (None, None, None)
        for field in ("coords", "counts", "next_counts", "reward_sum", "reward_sq_sum"):
            np.testing.assert_array_equal(getattr(sa, field), getattr(sb, field))
    mixed = merge_observations([group_observations(pieces[0]), lean])
    assert not mixed.has_ipw
    with pytest.raises(ValueError, match="without them"):
        lean.require_behaviour_prob("rtpm")
    with pytest.raises(ValueError, match="'state_obs' parameter of moment_entries"):
        moment_entries(lean.states[0])
    with pytest.raises(ValueError, match="importance-weighted"):
        fit_model("rtpm", lean, reward_rank=2, transition_rank=2, rng=0)
    with pytest.raises(ValueError, match=r"residual\('inv_prob_sum'\) needs"):
        lean.states[0].residual("inv_prob_sum")
    assert "ipw=False" in str(get_estimator("rtpm").skip_reason(lean))
    assert get_estimator("rtpm").skip_reason(full) is None


def test_merge_refuses_mismatched_or_empty_parts() -> None:
    from tesseract_mb.estimators.observations import (
        group_observations_chunked,
        merge_observations,
    )

    a = group_observations(sampled(2, 3, 3, 100, seed=0))
    b = group_observations(sampled(2, 4, 3, 100, seed=1))
    with pytest.raises(ValueError, match="'parts' parameter of merge_observations"):
        merge_observations([a, b])
    with pytest.raises(ValueError, match="'parts' parameter of merge_observations"):
        merge_observations([])
    with pytest.raises(TypeError, match="'parts' parameter of merge_observations"):
        merge_observations([a, a.states[0]])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="'chunks' parameter of group_observations_chunked"):
        group_observations_chunked(iter([]))
