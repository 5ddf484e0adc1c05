"""The sampler (``sample_transitions``), ``Dataset`` and its ``.npz`` files.

Statistical tests use fixed seeds and tolerances of five standard errors, so that a correct
sampler passes with overwhelming probability (a five-sigma event has probability ~6e-7 per
comparison) while a sampler that draws from the wrong distribution is far outside them. Where
samples along a chain are correlated, the standard error is the Markov-chain CLT one, computed
exactly from the fundamental matrix of P^pi.
"""

from __future__ import annotations

import math
import sys
import tracemalloc
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

import tesseract_mb
import tesseract_mb.cp
import tesseract_mb.sparse
from tesseract_mb import (
    MMDP,
    Dataset,
    fit_tabular,
    generate_mmdp,
    joint_probability,
    load_dataset,
    model_errors,
    random_policy,
    sample_transitions,
    save_dataset,
    save_mmdp,
    state_transition_matrix,
    stationary_distribution,
    uniform_policy,
)
from tesseract_mb.cp import to_dense

N_STATES, N_AGENTS, N_ACTIONS = 3, 2, 3
BIG = 200_000  # enough samples that five standard errors are below 0.01 (checked in the tests)


# ---------------------------------------------------------------------- fixtures and helpers
def small_mmdp(structure: str = "mixture", seed: int = 3) -> MMDP:
    # 3 states and 3^2 joint actions: 27 (s, u) pairs, so each repeats thousands of times.
    return generate_mmdp(
        N_AGENTS, N_ACTIONS, N_STATES, transition_rank=3, structure=structure, rng=seed
    )


def skewed_policy(seed: int = 103) -> np.ndarray:
    # Low concentration makes the policy far from uniform; delta keeps every action possible.
    return random_policy(N_STATES, N_AGENTS, N_ACTIONS, delta=0.02, concentration=0.3, rng=seed)


@pytest.fixture(scope="module")
def mmdp() -> MMDP:
    return small_mmdp()


@pytest.fixture(scope="module")
def policy() -> np.ndarray:
    return skewed_policy()


@pytest.fixture(scope="module")
def big_dataset(mmdp: MMDP, policy: np.ndarray) -> Dataset:
    return sample_transitions(mmdp, policy, BIG, n_chains=1000, reward_noise="none", rng=11)


@pytest.fixture
def dataset(mmdp: MMDP, policy: np.ndarray) -> Dataset:
    return sample_transitions(mmdp, policy, 503, n_chains=10, rng=5)


def markov_clt_sd(p: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Asymptotic sd of sqrt(T) * (state frequency - rho) for every state of an ergodic chain.

    sigma^2 = 2 <f, Z f>_rho - <f, f>_rho with f = 1[s] - rho(s), Z = (I - P + 1 rho^T)^-1.
    """
    ns = p.shape[0]
    z = np.linalg.inv(np.eye(ns) - p + np.outer(np.ones(ns), rho))
    out = np.empty(ns)
    for s in range(ns):
        f = (np.arange(ns) == s) - rho[s]
        out[s] = math.sqrt(2.0 * np.sum(rho * f * (z @ f)) - np.sum(rho * f * f))
    return out


def group_by_pair(d: Dataset) -> dict[tuple[int, ...], np.ndarray]:
    """Sample indices of every observed (s, u), by a Python dict (brute force, for tests)."""
    groups: dict[tuple[int, ...], list[int]] = defaultdict(list)
    for j, (s, u) in enumerate(zip(d.states.tolist(), d.actions.tolist(), strict=True)):
        groups[(s, *u)].append(j)
    return {k: np.array(v) for k, v in groups.items()}


def assert_same_dataset(a: Dataset, b: Dataset) -> None:
    for name in (
        "states",
        "actions",
        "rewards",
        "next_states",
        "behaviour_prob",
        "policies",
        "policy_index",
        "chain",
    ):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert (a.n_states, a.n_actions, a.reward_noise) == (b.n_states, b.n_actions, b.reward_noise)


# ---------------------------------------------------------------------- stationary behaviour
@pytest.mark.parametrize(("structure", "seed"), [("mixture", 3), ("independent", 3)])
def test_state_frequencies_approach_stationary_distribution(structure: str, seed: int) -> None:
    m = small_mmdp(structure, seed)
    pi = skewed_policy(100 + seed)
    d = sample_transitions(m, pi, BIG, n_chains=1000, burn_in=100, rng=seed)
    p = state_transition_matrix(m, pi)
    rho = stationary_distribution(p)
    # Burn-in bias decays like |lambda_2|^burn_in; make sure it is negligible.
    lam2 = np.sort(np.abs(np.linalg.eigvals(p)))[-2]
    assert lam2**100 < 1e-6
    # Five Markov-chain standard errors (1000 independent chains of 200 correlated steps).
    tol = 5.0 * markov_clt_sd(p, rho).max() / math.sqrt(BIG)
    assert tol < 0.01, "the test is meant to be tight"
    # The check must discriminate: the uniform policy's stationary law is outside tolerance.
    rho_uniform = stationary_distribution(
        state_transition_matrix(m, uniform_policy(N_STATES, N_AGENTS, N_ACTIONS))
    )
    assert np.abs(rho - rho_uniform).max() > 3 * tol
    freq = np.bincount(d.states, minlength=N_STATES) / d.n_samples
    assert np.abs(freq - rho).max() < tol, (freq, rho, tol)
    # The next states follow the same law (they are the states one step later).
    freq_next = np.bincount(d.next_states, minlength=N_STATES) / d.n_samples
    assert np.abs(freq_next - rho).max() < tol, (freq_next, rho, tol)


def test_next_state_frequencies_match_transition_rows(mmdp: MMDP, big_dataset: Dataset) -> None:
    groups = group_by_pair(big_dataset)
    frequent = sorted(groups, key=lambda k: -len(groups[k]))[:8]
    assert len(groups[frequent[-1]]) > 2000
    checked = 0
    for key in frequent:
        idx = groups[key]
        s, u = key[0], np.array(key[1:])
        p = mmdp.next_state_probs(np.array([s]), u[None, :])[0]
        freq = np.bincount(big_dataset.next_states[idx], minlength=N_STATES) / len(idx)
        # Given (s, u), next states are independent draws from P(s)(u, .): binomial errors.
        tol = 5.0 * np.sqrt(p * (1 - p) / len(idx)) + 1e-12
        assert np.all(np.abs(freq - p) <= tol), (key, freq, p, tol)
        checked += 1
    assert checked == 8


def test_actions_follow_the_policy_in_every_state(policy: np.ndarray, big_dataset: Dataset) -> None:
    d = big_dataset
    for s in range(N_STATES):
        rows = d.actions[d.states == s]
        assert rows.shape[0] > 20_000
        for i in range(N_AGENTS):
            freq = np.bincount(rows[:, i], minlength=N_ACTIONS) / rows.shape[0]
            p = policy[s, i]
            # Actions are drawn afresh given the state: binomial standard errors.
            tol = 5.0 * np.sqrt(p * (1 - p) / rows.shape[0]) + 1e-12
            assert np.all(np.abs(freq - p) <= tol), (s, i, freq, p)


# ---------------------------------------------------------------------- rewards
def test_reward_noise_none_is_exact(mmdp: MMDP, big_dataset: Dataset) -> None:
    d = big_dataset
    np.testing.assert_array_equal(d.rewards, mmdp.reward_at(d.states, d.actions))
    assert d.reward_noise == "none"


def test_bernoulli_rewards_are_binary_with_the_right_means(mmdp: MMDP, policy: np.ndarray) -> None:
    d = sample_transitions(mmdp, policy, BIG, reward_noise="bernoulli", rng=21)
    assert d.reward_noise == "bernoulli"
    assert set(np.unique(d.rewards).tolist()) == {0.0, 1.0}
    mean = mmdp.reward_at(d.states, d.actions)
    # Overall: the residuals have mean zero; sd of a Bernoulli is at most 1/2.
    assert abs(np.mean(d.rewards - mean)) < 5 * 0.5 / math.sqrt(BIG)
    groups = group_by_pair(d)
    for key, idx in groups.items():
        if len(idx) < 500:
            continue
        r = mean[idx[0]]
        tol = 5.0 * math.sqrt(r * (1 - r) / len(idx)) + 1e-12
        assert abs(d.rewards[idx].mean() - r) <= tol, (key, d.rewards[idx].mean(), r)


def test_gaussian_rewards_have_the_right_mean_and_scale(mmdp: MMDP, policy: np.ndarray) -> None:
    sigma = 0.3
    d = sample_transitions(mmdp, policy, BIG, reward_noise="gaussian", noise_scale=sigma, rng=22)
    assert d.reward_noise == "gaussian"
    resid = d.rewards - mmdp.reward_at(d.states, d.actions)
    # Five standard errors: sigma / sqrt(N) for the mean, ~sigma / sqrt(2N) for the sd.
    assert abs(resid.mean()) < 5 * sigma / math.sqrt(BIG)
    assert abs(resid.std() - sigma) < 5 * sigma / math.sqrt(2 * BIG)
    for key, idx in group_by_pair(d).items():
        if len(idx) >= 500:
            assert abs(resid[idx].mean()) < 5 * sigma / math.sqrt(len(idx)), key


def test_gaussian_noise_scale_zero_is_exact(mmdp: MMDP, policy: np.ndarray) -> None:
    d = sample_transitions(mmdp, policy, 1000, reward_noise="gaussian", noise_scale=0.0, rng=1)
    np.testing.assert_array_equal(d.rewards, mmdp.reward_at(d.states, d.actions))


# ---------------------------------------------------------------------- behaviour probabilities
def test_behaviour_prob_is_the_joint_policy_probability(
    policy: np.ndarray, big_dataset: Dataset
) -> None:
    d = big_dataset
    np.testing.assert_allclose(
        d.behaviour_prob, joint_probability(policy, d.states, d.actions), rtol=1e-14, atol=0
    )
    per_agent = d.per_agent_probs()
    assert per_agent.shape == (d.n_samples, N_AGENTS)
    for j in range(0, d.n_samples, 997):  # explicit loop on a sample of rows
        for i in range(N_AGENTS):
            assert per_agent[j, i] == policy[d.states[j], i, d.actions[j, i]]
    np.testing.assert_allclose(per_agent.prod(axis=1), d.behaviour_prob, rtol=1e-14, atol=0)
    np.testing.assert_array_equal(d.policies, policy[None])
    np.testing.assert_array_equal(d.policy_index, 0)


# ---------------------------------------------------------------------- chains and layout
def cycle_mmdp(n_states: int = 5) -> MMDP:
    """Deterministic cycle s -> s + 1 (mod |S|) under every joint action."""
    rewards, transitions = [], []
    for s in range(n_states):
        rewards.append((np.array([0.5]), [np.ones((N_ACTIONS, 1)) for _ in range(N_AGENTS)]))
        nxt = np.zeros((n_states, 1))
        nxt[(s + 1) % n_states, 0] = 1.0
        transitions.append((np.ones(1), [np.ones((N_ACTIONS, 1)) for _ in range(N_AGENTS)] + [nxt]))
    return MMDP.from_cp(rewards, transitions, 0.9)


@pytest.mark.parametrize(("n_samples", "n_chains"), [(1003, 10), (1000, 10), (7, 10), (50, 1)])
def test_rows_chains_and_time_major_layout(
    mmdp: MMDP, policy: np.ndarray, n_samples: int, n_chains: int
) -> None:
    d = sample_transitions(mmdp, policy, n_samples, n_chains=n_chains, rng=3)
    assert d.n_samples == n_samples
    for name in ("states", "rewards", "next_states", "behaviour_prob", "chain", "policy_index"):
        assert getattr(d, name).shape == (n_samples,), name
    assert d.actions.shape == (n_samples, N_AGENTS)
    np.testing.assert_array_equal(d.chain, np.arange(n_samples) % n_chains)
    # Row t * C + c is step t of chain c, so a chain's next state is its next row's state.
    if n_samples > n_chains:
        np.testing.assert_array_equal(d.next_states[:-n_chains], d.states[n_chains:])


def test_default_number_of_chains(mmdp: MMDP, policy: np.ndarray) -> None:
    small = sample_transitions(mmdp, policy, 500, rng=0)
    np.testing.assert_array_equal(small.chain, np.arange(500))  # min(N, 1000) chains
    large = sample_transitions(mmdp, policy, 2500, rng=0)
    np.testing.assert_array_equal(large.chain, np.arange(2500) % 1000)


def test_initial_states_and_burn_in() -> None:
    m = cycle_mmdp(5)
    pi = uniform_policy(5, N_AGENTS, N_ACTIONS)
    init = np.array([0, 1, 2, 3, 4, 4, 0])
    for burn_in in (0, 1, 3, 7):
        d = sample_transitions(m, pi, 70, n_chains=7, burn_in=burn_in, initial_states=init, rng=0)
        # On the cycle the state after b steps is init + b: burn-in steps are taken, unrecorded.
        np.testing.assert_array_equal(d.states[:7], (init + burn_in) % 5)
        steps = np.arange(70) // 7
        np.testing.assert_array_equal(d.states, (init[d.chain] + burn_in + steps) % 5)
        np.testing.assert_array_equal(d.next_states, (d.states + 1) % 5)


def test_burn_in_zero_starts_at_initial_states(mmdp: MMDP, policy: np.ndarray) -> None:
    init = np.array([2, 0, 1, 1, 2, 0])
    d = sample_transitions(mmdp, policy, 60, n_chains=6, burn_in=0, initial_states=init, rng=8)
    np.testing.assert_array_equal(d.states[:6], init)
    # Also as a list, and the default initial states are uniform over states.
    d2 = sample_transitions(
        mmdp, policy, 60, n_chains=6, burn_in=0, initial_states=init.tolist(), rng=8
    )
    assert_same_dataset(d, d2)
    first = sample_transitions(mmdp, policy, 30_000, n_chains=30_000, burn_in=0, rng=9).states
    # Uniform initial states: binomial sd sqrt(p (1-p) / N) with p = 1/3; five of them.
    freq = np.bincount(first, minlength=N_STATES) / first.shape[0]
    assert np.abs(freq - 1 / 3).max() < 5 * math.sqrt(2 / 9 / first.shape[0])


# ---------------------------------------------------------------------- seeds
def test_same_seed_same_dataset_and_different_seeds_differ(mmdp: MMDP, policy: np.ndarray) -> None:
    a = sample_transitions(mmdp, policy, 2000, rng=42)
    b = sample_transitions(mmdp, policy, 2000, rng=42)
    assert_same_dataset(a, b)
    c = sample_transitions(mmdp, policy, 2000, rng=np.random.default_rng(42))
    assert_same_dataset(a, c)
    d = sample_transitions(mmdp, policy, 2000, rng=43)
    assert not np.array_equal(a.actions, d.actions)
    assert not np.array_equal(a.rewards, d.rewards)
    assert not np.array_equal(a.next_states, d.next_states)


def test_generator_is_advanced_so_successive_calls_differ(mmdp: MMDP, policy: np.ndarray) -> None:
    gen = np.random.default_rng(0)
    a = sample_transitions(mmdp, policy, 500, rng=gen)
    b = sample_transitions(mmdp, policy, 500, rng=gen)
    assert not np.array_equal(a.actions, b.actions)


# ---------------------------------------------------------------------- never densify at scale
DENSE_LIMIT = 10**7


@pytest.fixture
def forbid_densifying(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Make the single dense-size guard fail above 10^7 entries, wherever it was imported."""
    original = tesseract_mb.cp.check_dense_size
    sizes: list[int] = []

    def guarded(shape, max_entries=None, *, what="tensor"):  # type: ignore[no-untyped-def]
        size = math.prod(int(s) for s in shape)
        sizes.append(size)
        if size > DENSE_LIMIT:
            raise AssertionError(f"densified a {what} of shape {tuple(shape)} ({size:.3g})")
        return original(shape, max_entries, what=what)

    patched = []
    for name, module in list(sys.modules.items()):
        if (
            name.startswith("tesseract_mb")
            and getattr(module, "check_dense_size", None) is original
        ):
            monkeypatch.setattr(module, "check_dense_size", guarded)
            patched.append(name)
    assert {"tesseract_mb.cp", "tesseract_mb.sparse"} <= set(patched), patched
    return sizes


def test_guard_patch_is_effective(forbid_densifying: list[int]) -> None:
    # The patched guard catches both dense paths (CP and sparse), even when asked to allow it.
    m = generate_mmdp(8, 10, 2, rng=0)
    with pytest.raises(AssertionError, match="densified"):
        to_dense(m.reward(0), max_entries=10**9)
    d = sample_transitions(m, uniform_policy(2, 8, 10), 100, rng=0)
    with pytest.raises(AssertionError, match="densified"):
        fit_tabular(d).reward_tables[0].to_dense(max_entries=10**9)
    assert [s for s in forbid_densifying if s > DENSE_LIMIT] == [10**8, 10**8]


def test_million_samples_ten_agents_never_densify(forbid_densifying: list[int]) -> None:
    n, nu, ns, n_samples = 10, 10, 4, 10**6  # |U|^n = 10^10 joint actions
    tracemalloc.start()
    try:
        m = generate_mmdp(n, nu, ns, rng=0)
        pi = random_policy(ns, n, nu, delta=0.05, rng=1)
        d = sample_transitions(m, pi, n_samples, rng=2)
        model = fit_tabular(d)
        errors = model_errors(m, model)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # A dense 10^10 tensor would need 80 GB; the columnar data are ~0.1 GB.
    assert peak < 2 * 10**9, f"peak allocation {peak / 1e9:.2f} GB"
    assert all(size <= DENSE_LIMIT for size in forbid_densifying)

    assert d.n_samples == n_samples
    assert d.actions.shape == (n_samples, n)
    np.testing.assert_allclose(
        d.behaviour_prob, joint_probability(pi, d.states, d.actions), rtol=1e-12, atol=0
    )
    assert int(model.state_counts.sum()) == n_samples
    assert sum(int(c.sum()) for c in model.counts) == n_samples
    np.testing.assert_array_equal(model.state_counts, np.bincount(d.states, minlength=ns))
    # At most 10^6 of the 10^10 joint actions are observed, so with the zero fill R-hat
    # misses almost all of ||R||: the relative error is close to one.
    assert 0.99 < errors.reward_relative < 1.01
    for s in range(ns):
        # Cross-check against the sparse module's own distance (a different formula).
        ref = model.transition_tables[s].distance_cp(m.transition(s))
        assert errors.transition_errors[s] == pytest.approx(ref, rel=1e-9)
        ref_r = model.reward_tables[s].distance_cp(m.reward(s))
        assert errors.reward_errors[s] == pytest.approx(ref_r, rel=1e-9)
    assert np.all(np.isfinite(errors.slice_errors))
    assert errors.epsilon == pytest.approx(
        max(errors.reward_errors.max(), errors.slice_errors.max())
    )


# ---------------------------------------------------------------------- files
def test_save_load_round_trip(tmp_path: Path, dataset: Dataset, mmdp: MMDP) -> None:
    other = sample_transitions(mmdp, skewed_policy(7), 200, reward_noise="bernoulli", rng=6)
    for i, d in enumerate([dataset, dataset.concatenate(other)]):
        path = tmp_path / f"data{i}.npz"
        assert save_dataset(d, path) == path
        back = load_dataset(path)
        assert_same_dataset(d, back)
        assert back.n_agents == d.n_agents
        assert not back.states.flags.writeable
    # A str path works too, and no temporary file is left behind.
    save_dataset(dataset, str(tmp_path / "s.npz"))
    assert_same_dataset(dataset, load_dataset(str(tmp_path / "s.npz")))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data0.npz", "data1.npz", "s.npz"]


def rewrite(src: Path, dst: Path, **changes: object) -> Path:
    """Copy a dataset file with some arrays replaced (or dropped, when the value is None)."""
    with np.load(src, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    np.savez(dst, **data)  # type: ignore[arg-type]
    return dst


@pytest.fixture
def saved(tmp_path: Path, dataset: Dataset) -> Path:
    return save_dataset(dataset, tmp_path / "good.npz")


def test_load_rejects_foreign_files(tmp_path: Path, mmdp: MMDP, saved: Path) -> None:
    text = tmp_path / "notes.npz"
    text.write_text("not a zip file")
    with pytest.raises(ValueError, match="not a tesseract-mb dataset file"):
        load_dataset(text)
    plain = tmp_path / "plain.npz"
    np.savez(plain, x=np.arange(3))
    with pytest.raises(ValueError, match="format tag"):
        load_dataset(plain)
    mmdp_file = save_mmdp(mmdp, tmp_path / "model.npz")
    with pytest.raises(ValueError, match="expected 'tesseract-mb/dataset'"):
        load_dataset(mmdp_file)
    with pytest.raises(ValueError, match="does not exist"):
        load_dataset(tmp_path / "missing.npz")


@pytest.mark.parametrize("version", [np.array(2), np.array(0), np.array([1, 1])])
def test_load_rejects_wrong_version(tmp_path: Path, saved: Path, version: np.ndarray) -> None:
    bad = rewrite(saved, tmp_path / "v.npz", format_version=version)
    with pytest.raises(ValueError, match="format version"):
        load_dataset(bad)
    no_version = rewrite(saved, tmp_path / "nov.npz", format_version=None)
    with pytest.raises(ValueError, match="format version"):
        load_dataset(no_version)


@pytest.mark.parametrize("field", ["states", "chain", "policies", "n_actions", "reward_noise"])
def test_load_rejects_missing_fields(tmp_path: Path, saved: Path, field: str) -> None:
    bad = rewrite(saved, tmp_path / "m.npz", **{field: None})
    with pytest.raises(ValueError, match=f"missing the fields \\['{field}'\\]"):
        load_dataset(bad)


def tampered_arrays(d: Dataset) -> dict[str, tuple[dict[str, np.ndarray], str]]:
    states_out = d.states.copy()
    states_out[3] = d.n_states
    next_neg = d.next_states.copy()
    next_neg[0] = -1
    rewards_nan = d.rewards.copy()
    rewards_nan[4] = np.nan
    pol = d.policies.copy()
    pol[0, 0] = pol[0, 0, ::-1]  # a different, still valid policy
    return {
        "behaviour_prob": ({"behaviour_prob": d.behaviour_prob * 1.01}, "behaviour_prob"),
        "policies": ({"policies": pol}, "behaviour_prob"),
        "policy_not_distribution": ({"policies": d.policies * 0.5}, "sum to one"),
        "states_out_of_range": ({"states": states_out}, "'states' must hold integers"),
        "next_negative": ({"next_states": next_neg}, "'next_states' must hold integers"),
        "nan_rewards": ({"rewards": rewards_nan}, "NaN"),
        "float_actions": ({"actions": d.actions.astype(float)}, "'actions'"),
        "short_chain": ({"chain": d.chain[:-1]}, "'chain' must have shape"),
        "policy_index": ({"policy_index": d.policy_index + 1}, "policy_index"),
        "n_states": ({"n_states": np.array(0)}, "n_states"),
        "reward_noise": ({"reward_noise": np.array("poisson")}, "reward_noise"),
        # Sizes must be stored as scalar ints: never truncated (3.5) or coerced ("3", True).
        "n_states_float": ({"n_states": np.array(3.5)}, "'n_states' parameter of Dataset"),
        "n_states_string": ({"n_states": np.array("3")}, "'n_states' parameter of Dataset"),
        "n_actions_bool": ({"n_actions": np.array(True)}, "'n_actions' parameter of Dataset"),
        "n_states_vector": ({"n_states": np.array([3])}, "'n_states' must be a scalar"),
        "noise_vector": ({"reward_noise": np.array(["none"])}, "'reward_noise' must be a scalar"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "behaviour_prob",
        "policies",
        "policy_not_distribution",
        "states_out_of_range",
        "next_negative",
        "nan_rewards",
        "float_actions",
        "short_chain",
        "policy_index",
        "n_states",
        "reward_noise",
        "n_states_float",
        "n_states_string",
        "n_actions_bool",
        "n_states_vector",
        "noise_vector",
    ],
)
def test_load_rejects_tampered_arrays(
    tmp_path: Path, saved: Path, dataset: Dataset, case: str
) -> None:
    changes, message = tampered_arrays(dataset)[case]
    bad = rewrite(saved, tmp_path / "t.npz", **changes)
    with pytest.raises(ValueError, match="is invalid") as info:
        load_dataset(bad)
    assert message in str(info.value)


UNPICKLED: list[str] = []


def _record_unpickling(tag: str) -> str:
    UNPICKLED.append(tag)
    return tag


class _PickleTrap:
    """Unpickling this object records it, so a test can prove that no pickle is loaded."""

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (_record_unpickling, ("unpickled",))


@pytest.mark.parametrize("field", ["rewards", "reward_noise", "format"])
def test_load_never_unpickles_object_arrays(tmp_path: Path, saved: Path, field: str) -> None:
    trap = np.empty(1, dtype=object)
    trap[0] = _PickleTrap()
    bad = rewrite(saved, tmp_path / "p.npz", **{field: trap})
    UNPICKLED.clear()
    with pytest.raises(ValueError, match="pickle|not a tesseract-mb"):
        load_dataset(bad)
    assert UNPICKLED == []
    # The trap works: loading with pickles allowed does run it.
    with np.load(bad, allow_pickle=True) as z:
        _ = z[field]
    assert UNPICKLED == ["unpickled"]
    UNPICKLED.clear()


def test_atomic_save_leaves_no_temporary_file(
    tmp_path: Path, dataset: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "d.npz"
    save_dataset(dataset, target)
    before = target.read_bytes()

    def fail_half_way(fh, **arrays):  # type: ignore[no-untyped-def]
        fh.write(b"PK partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", fail_half_way)
    with pytest.raises(OSError, match="disk full"):
        save_dataset(dataset, target)
    with pytest.raises(OSError, match="disk full"):
        save_dataset(dataset, tmp_path / "new.npz")
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]
    assert target.read_bytes() == before  # the old file is untouched


def test_save_rejects_bad_arguments(tmp_path: Path, dataset: Dataset) -> None:
    with pytest.raises(TypeError, match="'dataset' parameter of save_dataset must be a Dataset"):
        save_dataset({"states": dataset.states}, tmp_path / "x.npz")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="does not exist"):
        save_dataset(dataset, tmp_path / "no" / "such" / "dir.npz")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------- subset and concatenate
def test_subset_with_integer_and_boolean_index(dataset: Dataset) -> None:
    idx = np.array([5, 0, 17, 17, 400])
    sub = dataset.subset(idx)
    mask = dataset.states == 1
    by_mask = dataset.subset(mask)
    for name in ("states", "actions", "rewards", "next_states", "behaviour_prob", "chain"):
        full = getattr(dataset, name)
        np.testing.assert_array_equal(getattr(sub, name), full[idx], err_msg=name)
        np.testing.assert_array_equal(getattr(by_mask, name), full[mask], err_msg=name)
    np.testing.assert_array_equal(sub.policies, dataset.policies)
    assert sub.n_samples == 5
    assert by_mask.n_samples == int(mask.sum())
    assert (sub.n_states, sub.n_actions, sub.reward_noise) == (
        dataset.n_states,
        dataset.n_actions,
        dataset.reward_noise,
    )
    np.testing.assert_array_equal(sub.state_counts(), np.bincount(dataset.states[idx], minlength=3))


def test_concatenate_offsets_policies_and_chains(mmdp: MMDP, policy: np.ndarray) -> None:
    pi_b, pi_c = skewed_policy(1), skewed_policy(2)
    a = sample_transitions(mmdp, policy, 100, n_chains=4, rng=1)
    b = sample_transitions(mmdp, pi_b, 60, n_chains=3, rng=2)
    c = sample_transitions(mmdp, pi_c, 30, n_chains=5, rng=3)
    ab = a.concatenate(b)
    abc = ab.concatenate(c)
    assert abc.n_samples == 190
    np.testing.assert_array_equal(abc.policies, np.stack([policy, pi_b, pi_c]))
    np.testing.assert_array_equal(abc.policy_index, np.repeat([0, 1, 2], [100, 60, 30]))
    np.testing.assert_array_equal(abc.chain, np.concatenate([a.chain, b.chain + 4, c.chain + 7]))
    for name in ("states", "actions", "rewards", "next_states", "behaviour_prob"):
        np.testing.assert_array_equal(
            getattr(abc, name),
            np.concatenate([getattr(a, name), getattr(b, name), getattr(c, name)]),
            err_msg=name,
        )
    # Each sample's probabilities come from its own behaviour policy.
    np.testing.assert_array_equal(abc.per_agent_probs()[100:160], b.per_agent_probs())
    assert abc.reward_noise == "bernoulli"
    # Offsets also hold when the second dataset is itself a concatenation.
    a_bc = a.concatenate(b.concatenate(c))
    np.testing.assert_array_equal(a_bc.policy_index, abc.policy_index)
    np.testing.assert_array_equal(a_bc.chain, abc.chain)


def test_concatenate_rejects_incompatible_datasets(dataset: Dataset) -> None:
    other = sample_transitions(
        generate_mmdp(N_AGENTS, N_ACTIONS + 1, N_STATES, rng=0),
        uniform_policy(N_STATES, N_AGENTS, N_ACTIONS + 1),
        10,
        rng=0,
    )
    with pytest.raises(ValueError, match="cannot be concatenated"):
        dataset.concatenate(other)
    with pytest.raises(TypeError, match="Can only concatenate a Dataset"):
        dataset.concatenate("data")  # type: ignore[arg-type]


def test_dataset_is_read_only(dataset: Dataset) -> None:
    with pytest.raises(ValueError, match="read-only"):
        dataset.states[0] = 0
    with pytest.raises(AttributeError):
        dataset.n_states = 4  # type: ignore[misc]


# ---------------------------------------------------------------------- bad input
def bad_sampler_inputs() -> list[tuple[dict[str, object], type[Exception], str]]:
    pi = skewed_policy()
    negative = pi.copy()
    negative[0, 0, :2] = [-0.1, negative[0, 0, 0] + negative[0, 0, 1] + 0.1]
    nan = pi.copy()
    nan[1, 1, 1] = np.nan
    return [
        ({"policy": pi[:, :, :2]}, ValueError, r"'policy' parameter must have shape"),
        ({"policy": pi[:2]}, ValueError, r"'policy' parameter must have shape"),
        (
            {"policy": pi * 0.9},
            ValueError,
            r"must sum to one over actions: policy\[\d, \d\] sums to",
        ),
        ({"policy": negative}, ValueError, r"'policy' parameter must hold probabilities"),
        ({"policy": nan}, ValueError, r"'policy' parameter contains NaN"),
        ({"policy": "uniform"}, TypeError, r"'policy' parameter"),
        ({"n_samples": 0}, ValueError, r"'n_samples' parameter of sample_transitions"),
        ({"n_samples": -5}, ValueError, r"'n_samples'"),
        ({"n_samples": 10.0}, TypeError, r"'n_samples'"),
        ({"n_chains": 0}, ValueError, r"'n_chains'"),
        ({"burn_in": -1}, ValueError, r"'burn_in'"),
        ({"reward_noise": "poisson"}, ValueError, r"'reward_noise'.*'bernoulli'"),
        ({"reward_noise": None}, ValueError, r"'reward_noise'"),
        ({"noise_scale": -0.1}, ValueError, r"'noise_scale'.*\[0.0, 1000000.0\]"),
        ({"noise_scale": 1e300}, ValueError, r"'noise_scale'.*\[0.0, 1000000.0\]"),
        ({"noise_scale": math.inf}, ValueError, r"'noise_scale'"),
        ({"noise_scale": "0.1"}, TypeError, r"'noise_scale'"),
        ({"initial_states": [0, 1, 2]}, ValueError, r"'initial_states'.*4 integers"),
        ({"initial_states": [0, 1, 2, 3]}, ValueError, r"'initial_states'.*\[0, 2\]"),
        ({"initial_states": [0, -1, 2, 1]}, ValueError, r"'initial_states'"),
        ({"initial_states": [0.0, 1.0, 2.0, 1.0]}, ValueError, r"'initial_states'"),
        ({"initial_states": [[0, 1, 2, 1]]}, ValueError, r"'initial_states'"),
        ({"mmdp": "model"}, TypeError, r"'mmdp' parameter"),
        ({"rng": -1}, TypeError, r"'rng' parameter"),
        ({"rng": "seed"}, TypeError, r"'rng' parameter"),
    ]


@pytest.mark.parametrize(
    ("changes", "error", "match"),
    bad_sampler_inputs(),
    ids=[f"{next(iter(c))}-{i}" for i, (c, _, _) in enumerate(bad_sampler_inputs())],
)
def test_sample_transitions_rejects_bad_input(
    mmdp: MMDP, changes: dict[str, object], error: type[Exception], match: str
) -> None:
    kwargs: dict[str, object] = {
        "mmdp": mmdp,
        "policy": skewed_policy(),
        "n_samples": 40,
        "n_chains": 4,
        "rng": 0,
    }
    kwargs.update(changes)
    with pytest.raises(error, match=match):
        sample_transitions(**kwargs)  # type: ignore[arg-type]


def test_bad_options_are_rejected_before_any_random_draw(mmdp: MMDP, policy: np.ndarray) -> None:
    gen = np.random.default_rng(0)
    state = gen.bit_generator.state
    for kwargs in (
        {"reward_noise": "laplace"},
        {"noise_scale": -1.0},
        {"initial_states": np.array([9, 9])},
    ):
        with pytest.raises(ValueError, match="parameter of sample_transitions"):
            sample_transitions(mmdp, policy, 10**5, n_chains=2, rng=gen, **kwargs)  # type: ignore[arg-type]
    assert gen.bit_generator.state == state


def test_progress_bar_does_not_change_the_samples(
    mmdp: MMDP, policy: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    quiet = sample_transitions(mmdp, policy, 300, n_chains=30, rng=4)
    loud = sample_transitions(mmdp, policy, 300, n_chains=30, rng=4, progress=True)
    assert_same_dataset(quiet, loud)
    assert capsys.readouterr().out == ""  # progress goes to stderr, never stdout
