"""Tests of ``tesseract_mb.policies``: factorised policies and the quantities built from them.

Dense references: a factorised policy in state s is the rank-1 tensor (x)_i pi_i(.|s) over joint
actions (built here with ``np.multiply.outer``), and P^pi, R^pi are its contractions with the
dense P(s) and R(s) (``tesseract_mb.cp.to_dense``). Tolerances: ``TOL = 1e-12`` absolute for
probabilities and expectations (sums of at most a few thousand O(1) float64 terms).
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from tesseract_mb.cp import to_dense
from tesseract_mb.mmdp import STRUCTURES, generate_mmdp
from tesseract_mb.policies import (
    POLICY_TOL,
    check_policy,
    deterministic_policy,
    expected_rewards,
    joint_probability,
    mix_policies,
    random_policy,
    state_transition_matrix,
    stationary_distribution,
    uniform_policy,
)

TOL = 1e-12
#: random_policy renormalises after adding the floor, which may cost an ulp or two.
FLOOR_TOL = 1e-15


def dense_joint(pi_s: np.ndarray) -> np.ndarray:
    """pi(u | s) for every joint action u: the outer product of the n agents' distributions."""
    return functools.reduce(np.multiply.outer, list(pi_s))


def all_joint_actions(n_agents: int, n_actions: int) -> np.ndarray:
    shape = (n_actions,) * n_agents
    return np.stack(np.unravel_index(np.arange(n_actions**n_agents), shape), axis=1)


def random_stochastic(n: int, rng: np.random.Generator, floor: float = 0.0) -> np.ndarray:
    p = floor + rng.dirichlet(np.ones(n), size=n)
    return p / p.sum(axis=1, keepdims=True)


def left_perron_vector(p: np.ndarray) -> np.ndarray:
    """The left eigenvector of eigenvalue 1 (scipy.linalg.eig), normalised to sum one."""
    w, vl = scipy.linalg.eig(p, left=True, right=False)
    j = int(np.argmin(np.abs(w - 1.0)))
    assert abs(w[j] - 1.0) < 1e-10, f"no eigenvalue 1: closest {w[j]}"
    v = vl[:, j]
    v = v / v.sum()
    assert np.abs(v.imag).max() < 1e-10
    return v.real


# ---------------------------------------------------------------------------- constructors
@pytest.mark.parametrize(("ns", "n", "u"), [(1, 1, 1), (2, 3, 4), (4, 2, 7), (3, 10, 10)])
def test_uniform_policy(ns: int, n: int, u: int) -> None:
    pi = uniform_policy(ns, n, u)
    assert pi.shape == (ns, n, u)
    np.testing.assert_array_equal(pi, 1.0 / u)
    np.testing.assert_array_equal(check_policy(pi, n_states=ns, n_agents=n, n_actions=u), pi)


@pytest.mark.parametrize("func", [uniform_policy, random_policy])
def test_policy_constructors_reject_bad_sizes(func: Any) -> None:
    for bad, name in [((0, 2, 3), "n_states"), ((2, 0, 3), "n_agents"), ((2, 2, 0), "n_actions")]:
        with pytest.raises(ValueError, match=f"'{name}' parameter of {func.__name__}"):
            func(*bad)
    with pytest.raises(TypeError, match="'n_agents'"):
        func(2, True, 3)
    with pytest.raises(TypeError, match="'n_actions'"):
        func(2, 2, 3.0)


@pytest.mark.parametrize("u", [1, 2, 5, 10])
@pytest.mark.parametrize("delta_frac", [0.0, 0.01, 0.3, 0.999, 1.0])
def test_random_policy_floor(u: int, delta_frac: float) -> None:
    delta = delta_frac / u
    pi = random_policy(6, 4, u, delta=delta, rng=3)
    assert pi.shape == (6, 4, u)
    assert pi.min() >= delta - FLOOR_TOL, f"probability {pi.min():.17g} below delta={delta!r}"
    dev = np.abs(pi.sum(axis=2) - 1.0).max()
    assert dev <= TOL, f"rows sum to one only up to {dev:.3g}"
    check_policy(pi, n_states=6, n_agents=4, n_actions=u)
    if delta_frac == 1.0:
        np.testing.assert_allclose(pi, 1.0 / u, rtol=0, atol=FLOOR_TOL)


@settings(max_examples=100, deadline=None)
@given(
    ns=st.integers(1, 5),
    n=st.integers(1, 6),
    u=st.integers(1, 8),
    delta_frac=st.floats(0.0, 1.0),
    concentration=st.floats(1e-3, 20.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_random_policy_invariants_hypothesis(
    ns: int, n: int, u: int, delta_frac: float, concentration: float, seed: int
) -> None:
    delta = delta_frac / u
    pi = random_policy(ns, n, u, delta=delta, concentration=concentration, rng=seed)
    assert pi.shape == (ns, n, u)
    assert np.all(np.isfinite(pi)), "NaN or inf in a random policy"
    assert pi.min() >= delta - FLOOR_TOL, f"probability {pi.min():.17g} below delta={delta!r}"
    assert np.abs(pi.sum(axis=2) - 1.0).max() <= TOL
    np.testing.assert_array_equal(
        pi, random_policy(ns, n, u, delta=delta, concentration=concentration, rng=seed)
    )


def test_random_policy_seeding() -> None:
    a = random_policy(3, 4, 5, delta=0.05, rng=11)
    np.testing.assert_array_equal(a, random_policy(3, 4, 5, delta=0.05, rng=11))
    np.testing.assert_array_equal(
        a, random_policy(3, 4, 5, delta=0.05, rng=np.random.default_rng(11))
    )
    for seed in range(12, 17):
        assert not np.array_equal(a, random_policy(3, 4, 5, delta=0.05, rng=seed)), seed
    # Each (state, agent) gets its own draw.
    assert not np.array_equal(a[0, 0], a[0, 1])
    assert not np.array_equal(a[0, 0], a[1, 0])
    with pytest.raises(TypeError, match="'rng'"):
        random_policy(2, 2, 2, rng="seed")  # type: ignore[arg-type]


def test_random_policy_concentration_controls_spread() -> None:
    flat = random_policy(50, 4, 6, concentration=1e3, rng=0)
    peaked = random_policy(50, 4, 6, concentration=1e-2, rng=0)
    assert np.abs(flat - 1 / 6).max() < 0.1, "large concentration should be near uniform"
    assert peaked.max(axis=2).mean() > 0.8, "small concentration should be near one-hot"


@pytest.mark.parametrize(
    ("kwargs", "exc", "pattern"),
    [
        ({"delta": 0.25 + 1e-9}, ValueError, r"'delta' parameter of random_policy.*\[0.0, 0.25\]"),
        ({"delta": 0.5}, ValueError, "'delta'"),
        ({"delta": -0.01}, ValueError, "'delta'"),
        ({"delta": float("nan")}, ValueError, "'delta'"),
        ({"delta": True}, TypeError, "'delta'"),
        ({"concentration": 0.0}, ValueError, "'concentration'"),
        ({"concentration": -1.0}, ValueError, "'concentration'"),
        ({"concentration": float("inf")}, ValueError, "'concentration'"),
    ],
)
def test_random_policy_rejects_bad_parameters(
    kwargs: dict[str, Any], exc: type, pattern: str
) -> None:
    random_policy(2, 3, 4, delta=0.25, rng=0)  # control: delta = 1/|U| is allowed
    with pytest.raises(exc, match=pattern):
        random_policy(2, 3, 4, rng=0, **kwargs)


def test_deterministic_policy() -> None:
    actions = np.array([[0, 2, 1], [3, 3, 0]])
    pi = deterministic_policy(actions, 4)
    assert pi.shape == (2, 3, 4)
    check_policy(pi, n_states=2, n_agents=3, n_actions=4)
    for s, i in itertools.product(range(2), range(3)):
        expected = np.zeros(4)
        expected[actions[s, i]] = 1.0
        np.testing.assert_array_equal(pi[s, i], expected, err_msg=f"state {s} agent {i}")
    probs = joint_probability(pi, np.array([0, 0, 1]), np.array([[0, 2, 1], [0, 2, 0], actions[1]]))
    np.testing.assert_array_equal(probs, [1.0, 0.0, 1.0])
    np.testing.assert_array_equal(deterministic_policy(actions.tolist(), 4), pi)


@pytest.mark.parametrize(
    ("actions", "n_actions", "exc", "pattern"),
    [
        (np.array([0, 1]), 3, ValueError, "'actions'.*shape"),
        (np.zeros((2, 2, 2), dtype=int), 3, ValueError, "'actions'"),
        (np.array([[0.0, 1.0]]), 3, ValueError, "'actions'.*integer"),
        (np.array([[0, 3]]), 3, ValueError, r"'actions'.*\[0, 2\]"),
        (np.array([[-1, 0]]), 3, ValueError, "'actions'"),
        (np.array([[0, 1]]), 0, ValueError, "'n_actions'"),
        (np.array([[0, 1]]), True, TypeError, "'n_actions'"),
    ],
)
def test_deterministic_policy_rejects_bad_input(
    actions: np.ndarray, n_actions: Any, exc: type, pattern: str
) -> None:
    with pytest.raises(exc, match=pattern):
        deterministic_policy(actions, n_actions)


# ---------------------------------------------------------------------------- check_policy
def test_check_policy_accepts_and_converts() -> None:
    pi = [[[0.25, 0.75], [1, 0]]]
    out = check_policy(pi, n_states=1, n_agents=2, n_actions=2)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, np.array(pi, dtype=float))
    nearly = np.array([[[0.5, 0.5 + 0.5 * POLICY_TOL]]])
    check_policy(nearly)  # within the documented tolerance


def _bad(mutate: Any) -> np.ndarray:
    pi = uniform_policy(2, 3, 4)
    mutate(pi)
    return pi


def _set_item(index: tuple[int, ...], value: float) -> Any:
    def mutate(pi: np.ndarray) -> None:
        pi[index] = value

    return mutate


def _shift(pi: np.ndarray) -> None:
    pi[1, 2, 0] += 0.3
    pi[1, 2, 1] -= 0.3  # sums to one, one entry negative


BAD_POLICIES = [
    ("2d", np.full((3, 4), 0.25), {}, r"'policy' parameter must have shape \(\*, \*, \*\)"),
    ("4d", np.full((1, 2, 3, 4), 0.25), {}, "'policy'.*shape"),
    ("wrong-S", uniform_policy(3, 3, 4), {"n_states": 2}, r"shape \(2, \*, \*\).*\(3, 3, 4\)"),
    ("wrong-n", uniform_policy(2, 2, 4), {"n_agents": 3}, r"shape \(\*, 3, \*\)"),
    ("wrong-U", uniform_policy(2, 3, 5), {"n_actions": 4}, r"shape \(\*, \*, 4\)"),
    ("negative", _bad(_shift), {}, r"'policy'.*policy\[1, 2, 1\] = -0.05 is negative"),
    ("not-one", _bad(_set_item((0, 1, 3), 0.3)), {}, r"policy\[0, 1\] sums to 1.05"),
    ("zero-row", _bad(_set_item((1, 0, slice(None)), 0.0)), {}, r"policy\[1, 0\] sums to 0"),
    ("tol", _bad(_set_item((0, 0, 0), 0.25 + 1e-7)), {}, r"policy\[0, 0\]"),
    ("nan", _bad(_set_item((0, 2, 1), np.nan)), {}, "'policy'.*NaN"),
    ("inf", _bad(_set_item((1, 1, 1), np.inf)), {}, "'policy'.*infinity"),
]


@pytest.mark.parametrize(
    ("policy", "sizes", "pattern"), [pytest.param(p, k, m, id=i) for i, p, k, m in BAD_POLICIES]
)
def test_check_policy_rejects(policy: np.ndarray, sizes: dict[str, int], pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        check_policy(policy, **sizes)


def test_check_policy_names_the_parameter_and_rejects_non_numbers() -> None:
    bad = uniform_policy(1, 2, 2)
    bad[0, 0] = [0.9, 0.2]
    with pytest.raises(ValueError, match=r"behaviour\[0, 0\] sums to 1.1"):
        check_policy(bad, name="behaviour")
    with pytest.raises(ValueError, match="'behaviour' parameter must have shape"):
        check_policy(np.ones(3), name="behaviour")
    with pytest.raises(TypeError, match="'policy' parameter must be real numbers"):
        check_policy("uniform")
    with pytest.raises(TypeError, match="'policy'"):
        check_policy([[[0.5, "x"]]])


# ---------------------------------------------------------------------------- joint probability
@settings(max_examples=60, deadline=None)
@given(
    ns=st.integers(1, 3),
    n=st.integers(1, 4),
    u=st.integers(1, 5),
    delta_frac=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_joint_probability_matches_dense_outer_product(
    ns: int, n: int, u: int, delta_frac: float, seed: int
) -> None:
    pi = random_policy(ns, n, u, delta=delta_frac / u, concentration=0.5, rng=seed)
    joint = all_joint_actions(n, u)
    for s in range(ns):
        probs = joint_probability(pi, np.full(joint.shape[0], s), joint)
        ref = dense_joint(pi[s]).reshape(-1)
        np.testing.assert_allclose(probs, ref, rtol=1e-14, atol=0, err_msg=f"state {s}")
        assert abs(probs.sum() - 1.0) <= TOL, f"state {s}: sums to {probs.sum():.17g}"
        assert probs.min() >= (delta_frac / u) ** n * (1 - 1e-12)
    # A mixed, shuffled batch over states.
    rng = np.random.default_rng(seed)
    states = rng.integers(0, ns, size=40)
    actions = rng.integers(0, u, size=(40, n))
    dense = np.stack([dense_joint(pi[s]) for s in range(ns)])
    np.testing.assert_allclose(
        joint_probability(pi, states, actions), dense[(states, *actions.T)], rtol=1e-14, atol=0
    )


def test_joint_probability_per_agent_product_explicit() -> None:
    pi = np.array([[[0.2, 0.8], [0.6, 0.4], [0.5, 0.5]]])
    probs = joint_probability(pi, [0, 0], [[0, 1, 0], [1, 0, 1]])
    np.testing.assert_allclose(probs, [0.2 * 0.4 * 0.5, 0.8 * 0.6 * 0.5], rtol=1e-15)


def test_joint_probability_rejects_bad_batches() -> None:
    pi = uniform_policy(2, 3, 4)
    good_s, good_a = np.array([0, 1]), np.array([[0, 1, 2], [3, 0, 1]])
    joint_probability(pi, good_s, good_a)  # control
    assert joint_probability(pi, np.zeros(0, dtype=int), np.zeros((0, 3), dtype=int)).shape == (0,)
    bad = [
        (np.array([[0, 1]]), good_a, "'states' must have shape"),
        (good_s, np.array([[0, 1], [0, 1]]), r"'actions' shape \(N, 3\)"),
        (good_s, good_a[:1], "'actions' shape"),
        (np.array([0, 2]), good_a, r"'states' must hold integers in \[0, 1\]"),
        (np.array([-1, 0]), good_a, "'states' must hold integers"),
        (np.array([0.0, 1.0]), good_a, "'states' must hold integers"),
        (good_s, np.array([[0, 1, 4], [0, 0, 0]]), r"'actions' must hold integers in \[0, 3\]"),
        (good_s, np.array([[0, -1, 0], [0, 0, 0]]), "'actions' must hold integers"),
        (good_s, good_a.astype(float), "'actions' must hold integers"),
    ]
    for states, actions, pattern in bad:
        with pytest.raises(ValueError, match=pattern):
            joint_probability(pi, states, actions)
    with pytest.raises(ValueError, match="'policy'"):
        joint_probability(pi * 2, good_s, good_a)


# ---------------------------------------------------------------------------- mix_policies
def test_mix_policies() -> None:
    rng = np.random.default_rng(0)
    pi = random_policy(3, 2, 5, rng=rng)
    other = uniform_policy(3, 2, 5)
    for w in (0.0, 0.1, 0.5, 1.0):
        mixed = mix_policies(pi, other, w)
        np.testing.assert_allclose(mixed, (1 - w) * pi + w * other, rtol=0, atol=1e-15)
        check_policy(mixed, n_states=3, n_agents=2, n_actions=5)
        assert mixed.min() >= w / 5 - FLOOR_TOL, "epsilon-greedy floor w/|U| not respected"
    np.testing.assert_array_equal(mix_policies(pi, other, 0.0), pi)
    np.testing.assert_array_equal(mix_policies(pi, other, 1.0), other)
    greedy = deterministic_policy(np.array([[0, 1], [2, 3], [4, 0]]), 5)
    eps = mix_policies(greedy, other, 0.2)
    np.testing.assert_allclose(eps.max(axis=2), 0.8 + 0.2 / 5, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    ("policy", "other", "weight", "exc", "pattern"),
    [
        (uniform_policy(2, 2, 3), uniform_policy(2, 2, 3), 1.5, ValueError, "'weight'"),
        (uniform_policy(2, 2, 3), uniform_policy(2, 2, 3), -0.1, ValueError, "'weight'"),
        (uniform_policy(2, 2, 3), uniform_policy(2, 2, 3), float("nan"), ValueError, "'weight'"),
        (uniform_policy(2, 2, 3), uniform_policy(2, 2, 3), "0.5", TypeError, "'weight'"),
        (uniform_policy(2, 2, 3), uniform_policy(2, 2, 4), 0.5, ValueError, "'other'.*shape"),
        (uniform_policy(2, 2, 3), uniform_policy(3, 2, 3), 0.5, ValueError, "'other'.*shape"),
        (uniform_policy(2, 2, 3), -uniform_policy(2, 2, 3), 0.5, ValueError, "'other'.*negative"),
        (2 * uniform_policy(2, 2, 3), uniform_policy(2, 2, 3), 0.5, ValueError, r"policy\[0, 0\]"),
    ],
)
def test_mix_policies_rejects_bad_input(
    policy: np.ndarray, other: np.ndarray, weight: Any, exc: type, pattern: str
) -> None:
    with pytest.raises(exc, match=pattern):
        mix_policies(policy, other, weight)


# ---------------------------------------------------------------------------- P^pi and R^pi
CHAIN_CASES = [
    pytest.param(structure, n, u, ns, k1, k2, seed, id=f"{structure}-n{n}-U{u}-S{ns}-s{seed}")
    for structure in STRUCTURES
    for (n, u, ns, k1, k2, seed) in [
        (1, 3, 2, 1, 1, 0),
        (2, 3, 3, 2, 2, 1),
        (3, 4, 2, 3, 3, 2),
        (4, 3, 4, 2, 3, 3),
        (2, 5, 1, 1, 2, 4),
    ]
]


@pytest.mark.parametrize(("structure", "n", "u", "ns", "k1", "k2", "seed"), CHAIN_CASES)
def test_state_transition_matrix_and_expected_rewards_match_dense(
    structure: str, n: int, u: int, ns: int, k1: int, k2: int, seed: int
) -> None:
    m = generate_mmdp(n, u, ns, reward_rank=k1, transition_rank=k2, structure=structure, rng=seed)
    policies = {
        "random": random_policy(ns, n, u, delta=0.02, concentration=0.7, rng=seed),
        "uniform": uniform_policy(ns, n, u),
        "deterministic": deterministic_policy(
            np.random.default_rng(seed).integers(0, u, size=(ns, n)), u
        ),
    }
    for name, pi in policies.items():
        p_pi = state_transition_matrix(m, pi)
        r_pi = expected_rewards(m, pi)
        assert p_pi.shape == (ns, ns)
        assert r_pi.shape == (ns,)
        for s in range(ns):
            joint = dense_joint(pi[s])
            p_dense = to_dense(m.transition(s))
            r_dense = to_dense(m.reward(s))
            ref_p = np.tensordot(joint, p_dense, axes=n)  # sum_u pi(u|s) P(s)(u, s')
            ref_r = np.tensordot(joint, r_dense, axes=n)
            np.testing.assert_allclose(
                p_pi[s], ref_p, rtol=0, atol=TOL, err_msg=f"{name} policy: P^pi[{s}]"
            )
            assert abs(r_pi[s] - ref_r) <= TOL, f"{name} policy: R^pi[{s}] {r_pi[s]} vs {ref_r}"
        assert np.abs(p_pi.sum(axis=1) - 1.0).max() <= TOL, f"{name}: P^pi not row-stochastic"
        assert p_pi.min() >= 1e-3 - TOL, f"{name}: P^pi below min_prob"
        assert r_pi.min() >= 0.0
        assert r_pi.max() <= 1.0 + TOL


@pytest.mark.parametrize("structure", STRUCTURES)
def test_chain_quantities_on_a_large_instance_without_densifying(structure: str) -> None:
    n, u, ns = 10, 10, 4
    m = generate_mmdp(n, u, ns, reward_rank=3, transition_rank=3, structure=structure, rng=5)
    rng = np.random.default_rng(6)
    # A deterministic policy picks one joint action per state: P^pi and R^pi are the model at
    # that action, computed by the batched evaluators (a different code path).
    acts = rng.integers(0, u, size=(ns, n))
    det = deterministic_policy(acts, u)
    states = np.arange(ns)
    np.testing.assert_allclose(
        state_transition_matrix(m, det), m.next_state_probs(states, acts), rtol=0, atol=TOL
    )
    np.testing.assert_allclose(expected_rewards(m, det), m.reward_at(states, acts), atol=TOL)
    # A random policy: P^pi is the mean of P(s)(u, .) over u ~ pi; Monte Carlo with 40000
    # draws per state has standard error < 0.5 / 200 = 0.0025, the tolerance is 0.015.
    pi = random_policy(ns, n, u, delta=0.01, rng=rng)
    p_pi = state_transition_matrix(m, pi)
    r_pi = expected_rewards(m, pi)
    assert np.abs(p_pi.sum(axis=1) - 1.0).max() <= TOL
    draws = 40000
    for s in range(ns):
        cum = np.cumsum(pi[s], axis=1)
        sampled = (rng.random((draws, n, 1)) > cum[None]).sum(axis=2)
        sampled = np.minimum(sampled, u - 1)
        st_ = np.full(draws, s)
        mc_p = m.next_state_probs(st_, sampled).mean(axis=0)
        mc_r = m.reward_at(st_, sampled).mean()
        np.testing.assert_allclose(p_pi[s], mc_p, rtol=0, atol=0.015, err_msg=f"P^pi[{s}] vs MC")
        assert abs(r_pi[s] - mc_r) <= 0.015, f"R^pi[{s}] = {r_pi[s]:.4f} vs MC {mc_r:.4f}"


def test_chain_quantities_reject_bad_input() -> None:
    m = generate_mmdp(2, 3, 2, rng=0)
    for func in (state_transition_matrix, expected_rewards):
        with pytest.raises(TypeError, match="'mmdp'"):
            func("mmdp", uniform_policy(2, 2, 3))
        with pytest.raises(ValueError, match=r"'policy'.*shape \(2, 2, 3\)"):
            func(m, uniform_policy(3, 2, 3))
        with pytest.raises(ValueError, match=r"'policy'.*shape \(2, 2, 3\)"):
            func(m, uniform_policy(2, 2, 4))
        with pytest.raises(ValueError, match="'policy'.*NaN"):
            func(m, np.full((2, 2, 3), np.nan))


# ---------------------------------------------------------------------------- stationary
def _check_stationary(p: np.ndarray, label: str) -> np.ndarray:
    rho = stationary_distribution(p)
    assert rho.shape == (p.shape[0],), label
    assert rho.min() >= 0.0, f"{label}: negative mass {rho.min():.3g}"
    assert abs(rho.sum() - 1.0) <= TOL, f"{label}: sums to {rho.sum():.17g}"
    resid = np.abs(rho @ p - rho).max()
    assert resid <= TOL, f"{label}: |rho P - rho| = {resid:.3g}"
    return rho


@settings(max_examples=100, deadline=None)
@given(size=st.integers(1, 9), floor=st.floats(0.0, 1.0), seed=st.integers(0, 2**32 - 1))
def test_stationary_distribution_random_stochastic_matrices(
    size: int, floor: float, seed: int
) -> None:
    p = random_stochastic(size, np.random.default_rng(seed), floor=floor)
    rho = _check_stationary(p, f"size={size} floor={floor} seed={seed}")
    np.testing.assert_allclose(rho, left_perron_vector(p), rtol=0, atol=1e-10)


def test_stationary_distribution_known_chains() -> None:
    np.testing.assert_allclose(
        _check_stationary(np.array([[0.0, 1.0], [1.0, 0.0]]), "2-cycle"), [0.5, 0.5], atol=TOL
    )
    a, b = 0.3, 0.1
    two = np.array([[1 - a, a], [b, 1 - b]])
    np.testing.assert_allclose(
        _check_stationary(two, "two-state"), [b / (a + b), a / (a + b)], atol=TOL
    )
    cycle = np.roll(np.eye(5), 1, axis=1)  # periodic, uniform stationary distribution
    np.testing.assert_allclose(_check_stationary(cycle, "5-cycle"), np.full(5, 0.2), atol=TOL)
    # Doubly stochastic -> uniform.
    ds = 0.5 * np.eye(4) + 0.5 * np.roll(np.eye(4), 1, axis=0)
    np.testing.assert_allclose(_check_stationary(ds, "doubly stochastic"), 0.25, atol=TOL)
    # Sparse ergodic chain (birth-death): detailed balance gives rho.
    bd = np.array([[0.5, 0.5, 0.0], [0.25, 0.5, 0.25], [0.0, 0.5, 0.5]])
    np.testing.assert_allclose(_check_stationary(bd, "birth-death"), [0.25, 0.5, 0.25], atol=TOL)
    np.testing.assert_allclose(_check_stationary(np.ones((1, 1)), "1 state"), [1.0], atol=TOL)


@pytest.mark.parametrize("structure", STRUCTURES)
def test_stationary_distribution_of_a_policy_chain(structure: str) -> None:
    m = generate_mmdp(3, 3, 5, structure=structure, rng=8)
    p_pi = state_transition_matrix(m, random_policy(5, 3, 3, delta=0.05, rng=9))
    rho = _check_stationary(p_pi, structure)
    np.testing.assert_allclose(rho, left_perron_vector(p_pi), rtol=0, atol=1e-10)
    assert rho.min() >= 1e-3 - TOL, "every state has at least min_prob mass (ergodic chain)"


@pytest.mark.parametrize(
    ("matrix", "pattern"),
    [
        pytest.param(np.full((2, 3), 1 / 3), "'transition_matrix' must be square", id="2x3"),
        pytest.param(np.full(3, 1 / 3), "'transition_matrix' must be square", id="1d"),
        pytest.param(np.full((2, 2, 2), 0.5), "'transition_matrix' must be square", id="3d"),
        pytest.param(np.zeros((0, 0)), "'transition_matrix'", id="empty"),
        pytest.param(np.array([[1.2, -0.2], [0.5, 0.5]]), "row-stochastic", id="negative"),
        pytest.param(np.array([[0.6, 0.6], [0.5, 0.5]]), "row-stochastic", id="row-sum"),
        pytest.param(np.array([[0.5, 0.5], [0.5, 0.5 - 1e-6]]), "row-stochastic", id="row-sum-tol"),
        pytest.param(np.array([[np.nan, 1.0], [0.5, 0.5]]), "row-stochastic", id="nan"),
        pytest.param(np.array([[np.inf, 1.0], [0.5, 0.5]]), "row-stochastic", id="inf"),
        pytest.param(np.zeros((3, 3)), "row-stochastic", id="zeros"),
    ],
)
def test_stationary_distribution_rejects_non_stochastic(matrix: np.ndarray, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        stationary_distribution(matrix)


def test_dense_joint_reference_is_a_distribution() -> None:
    """The reference itself: the outer product has |U|^n entries and sums to one."""
    pi = random_policy(1, 3, 4, rng=0)[0]
    joint = dense_joint(pi)
    assert joint.shape == (4, 4, 4)
    assert math.isclose(joint.sum(), 1.0, abs_tol=TOL)
    assert joint[1, 2, 3] == pytest.approx(pi[0, 1] * pi[1, 2] * pi[2, 3], rel=1e-15)


# ---------------------------------------------------------------------------- size bounds
@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda: uniform_policy(2, 2, 10**9), r"uniform_policy: n_states=2, n_agents=2 and "),
        (lambda: uniform_policy(2, 3, [2, 2, 10**9]), r"max\(n_actions\)=1000000000 make"),
        (lambda: random_policy(10**5, 10**4, 2, rng=0), "per-agent distributions"),
        (lambda: random_policy(4, 2, 2**40, rng=0), r"random_policy: .* GiB\); at most 1e\+08"),
        (
            lambda: deterministic_policy(np.zeros((2, 2), dtype=int), 10**9),
            r"'actions' of shape \(2, 2\) and n_actions=1000000000 make",
        ),
    ],
)
def test_policy_constructors_refuse_huge_policies_before_allocating(
    call: Any, pattern: str
) -> None:
    with pytest.raises(ValueError, match=pattern):
        call()


def test_policy_sizes_are_declared_and_numpy_ints_accepted() -> None:
    with pytest.raises(ValueError, match=r"'n_states' parameter of uniform_policy.*\[1, 1"):
        uniform_policy(2**62, 2, 2)
    with pytest.raises(ValueError, match="'n_agents' parameter of random_policy"):
        random_policy(2, 10**20, 2)
    pi = uniform_policy(np.int64(2), np.int32(3), np.int8(4))
    assert pi.shape == (2, 3, 4)
    assert uniform_policy(1, 2, np.array(3)).shape == (1, 2, 3)


@pytest.mark.parametrize(
    ("counts", "exc", "pattern"),
    [
        ([0], ValueError, r"'action_counts' parameter of check_policy must be an int in \[1"),
        ([], ValueError, "'action_counts' parameter of check_policy must be a non-empty"),
        ("ab", TypeError, "'action_counts' parameter of check_policy"),
        ([1.5], TypeError, "'action_counts'"),
    ],
)
def test_check_policy_rejects_bad_action_counts(counts: Any, exc: type, pattern: str) -> None:
    np.testing.assert_array_equal(
        check_policy(np.full((1, 1, 2), 0.5), action_counts=np.array([2])), 0.5
    )
    with pytest.raises(exc, match=pattern):
        check_policy(np.full((1, 1, 2), 0.5), action_counts=counts)
